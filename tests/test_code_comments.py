"""Comments and docstrings in the package say what and why: measurement history (timings, rates,
CPU models, dev-seed counts, references to the README's prose) lives in docs/, not in code."""

import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# A timing, throughput or rate with its number, a CPU model, a dev-seed count, the README's prose,
# "measured" with a number. Units without a number (steps/s as a column name) are not history; the
# few specifications a rate matches (a 25 % darker rim, 10-35 % of a radius) fit in ALLOWED.
HISTORY = re.compile(
    r"\b\d+(\.\d+)? ?(ms|min|minutes|hours?|s)\b(?! *[=(])"  # a duration
    r"|\b(EPYC|Xeon|Ryzen)\b"  # a CPU model
    r"|\b\d+ of (8|12|16|24|32|48|96)\b"  # a count of episodes
    r"|README's|README (says|shows|table)"  # the project README's prose
    r"|measured[^.]*\d"  # a measurement with its number
    r"|\d(\.\d+)?x (faster|slower)"
    r"|\b\d+(\.\d+)? ?(steps|samples|actions|frames)/s"  # a throughput
    r"|\b(?!95 ?%)\d+(\.\d+)? ?%",  # a rate (the 95 % of an interval is a definition)
    re.I,
)
PACKAGES = ("lerobot_endowam", "envs", "lerobot_policy_endowam.py")
ALLOWED = 10


def history_lines() -> list[str]:
    hits = []
    for name in PACKAGES:
        path = ROOT / name
        for file in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            for tok in tokenize.generate_tokens(io.StringIO(file.read_text()).readline):
                if tok.type not in (tokenize.COMMENT, tokenize.STRING):
                    continue
                for i, line in enumerate(tok.string.splitlines()):
                    if HISTORY.search(line):
                        hits.append(f"{file.relative_to(ROOT)}:{tok.start[0] + i}: {line.strip()}")
    return hits


def test_code_carries_at_most_a_few_lines_of_measurement_history():
    hits = history_lines()
    assert len(hits) <= ALLOWED, (
        "measurement history in code (move it to docs/experiments.md):\n" + "\n".join(hits)
    )


def test_the_check_finds_history():
    assert HISTORY.search("# 29 ms a step against 8 fused")
    assert HISTORY.search('"""the rule reaches 46 of 48 dev episodes"""')
    assert HISTORY.search("# on a 2-core AMD EPYC")
    assert HISTORY.search("# 620-640 steps/s at 128 px") and HISTORY.search("found 31-54 % of the pixels")
    assert not HISTORY.search("# a 95 % Wilson interval, in steps/s")
