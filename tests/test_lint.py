"""`ruff check` (the rules of pyproject.toml) passes on the packages, the tests and the
benchmarks: a lint finding fails the suite with ruff's own report."""

import os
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
