"""Determinism: the same command with the same seed, run twice in fresh processes, writes
bit-identical files (simulation, noise and file writing; the sweep's kill/resume test in
test_cohort.py checks the same of cohorts)."""

import subprocess
import sys


def _synth(out):
    cmd = [sys.executable, "-m", "cvsjax.cli", "synth", "--preset", "imi", "--set", "dc=0.25",
           "--signals", "P_lv,P_ao,Q_mt,A_mt", "--noise", "0.02", "--rate", "250", "--beats", "2",
           "--seed", "7", "--out", str(out)]  # fmt: skip
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]


def test_same_seed_same_bytes(tmp_path):
    a, b = tmp_path / "a" / "p.csv", tmp_path / "b" / "p.csv"
    _synth(a)
    _synth(b)
    for suffix in (".csv", ".json"):
        assert a.with_suffix(suffix).read_bytes() == b.with_suffix(suffix).read_bytes(), suffix
    assert len(a.read_bytes().splitlines()) > 100
