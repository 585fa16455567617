"""`ruff check` (the rules of pyproject.toml) passes on the packages, the tests and the
benchmarks: a lint finding fails the suite with ruff's own report. And the code and the docs
speak of the project in the present tense: no narrative of its own past."""

import glob
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHECKED = ("cvsjax", "identification", "tests", "benchmarks")


def test_ruff_check_passes():
    run = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "--no-cache", *CHECKED],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr


HISTORY = tuple(
    re.compile(pattern, re.IGNORECASE)
    for pattern in (
        r"\bsession \d+",
        r"\bissue \d+",
        r"\bissue #?\d+",
        r"\bsessions? of this issue",
        r"\bthis session\b",
        r"\bsession's\b",
    )
)
"""Narratives of the project's own past (a work session or a ticket named by its number):
the code and the docs say what is true now; history lives in git. The word "session" alone
is not matched: pytest's `scope="session"` is code."""


def _scanned():
    """README.md, docs/*.md, notebooks/README.md, benchmarks/RESULTS.md and every .py file of
    the checked packages but this one, as paths relative to the repository's root."""
    paths = ["README.md", "notebooks/README.md", "benchmarks/RESULTS.md"]
    paths += sorted(glob.glob("docs/*.md", root_dir=ROOT))
    for package in CHECKED:
        paths += sorted(glob.glob(f"{package}/**/*.py", root_dir=ROOT, recursive=True))
    return [p for p in paths if os.path.normpath(p) != os.path.join("tests", "test_lint.py")]


def test_no_history_narrative():
    hits = []
    for path in _scanned():
        with open(os.path.join(ROOT, path), encoding="utf-8") as f:
            lines = f.read().splitlines()
        hits += [f"{path}:{number}: {line.strip()}" for number, line in enumerate(lines, 1)
                 if any(pattern.search(line) for pattern in HISTORY)]  # fmt: skip
    assert not hits, "narrative of the project's past (say what is true now):\n" + "\n".join(hits)
