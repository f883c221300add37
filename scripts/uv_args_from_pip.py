"""The pip settings uv needs, as uv's command-line flags, one per line (flag, then value).

uv reads no pip configuration, so `scripts/setup.sh` hands it the indexes, find-links,
constraints and certificate pip would use here: pip's configuration files and PIP_* variables,
merged with pip's own precedence for `pip install`: the later file or variable wins, and in a
file the [install] section over [global]; other commands' sections do not count. Run with the .venv's Python:
    .venv/bin/python scripts/uv_args_from_pip.py
"""

from pip._internal.configuration import Configuration

# pip option -> uv flag; each value may be a space-separated list, as in pip.conf.
FLAGS = {"index-url": "--index-url", "extra-index-url": "--extra-index-url", "find-links": "--find-links",
         "constraint": "--constraint", "cert": "--cert"}


def main() -> None:
    conf = Configuration(isolated=False)
    conf.load()
    last = {}
    for _, values in conf.items():  # pip's override order: global, user, site files, then PIP_* variables
        for section in ("global", "install", ":env:"):
            for key, value in values.items():
                if key.startswith(section + "."):
                    last[key.removeprefix(section + ".")] = value
    for key, flag in FLAGS.items():
        for value in last.get(key, "").split():
            print(flag)
            print(value)


if __name__ == "__main__":
    main()
