# pre-commit install  (then every commit runs what CI's lint step runs)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.5  # the ruff pinned in pyproject's test extra
    hooks:
      - id: ruff
        args: [--fix]
      - id: ruff-format
  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v5.0.0
    hooks:
      - id: check-yaml
      - id: check-toml
      - id: end-of-file-fixer
      - id: trailing-whitespace
      - id: check-added-large-files
        args: [--maxkb=25000]  # the shipped checkpoint (19 MB) is the largest file
