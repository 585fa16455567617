"""Determinism: the same command with the same seed, run twice in fresh processes, writes
bit-identical files (simulation, noise and file writing; the sweep's kill/resume test in
test_cohort.py checks the same of cohorts). The first run starts from an empty
compilation cache and fills it, the second loads from it: results do not depend on
whether the cache was warm."""

import os
import subprocess
import sys


def _run(args, cache, timeout=600):
    env = dict(os.environ, CVSJAX_CACHE_DIR=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    run = subprocess.run([sys.executable, *args], capture_output=True, text=True,
                         timeout=timeout, env=env)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


def _synth(out, cache):
    _run(["-m", "cvsjax.cli", "synth", "--preset", "imi", "--set", "dc=0.25",
          "--signals", "P_lv,P_ao,Q_mt,A_mt", "--noise", "0.02", "--rate", "250", "--beats", "2",
          "--seed", "7", "--out", str(out)], cache)  # fmt: skip


def test_same_seed_same_bytes_from_a_cold_and_a_warm_compilation_cache(tmp_path):
    a, b, cache = tmp_path / "a" / "p.csv", tmp_path / "b" / "p.csv", tmp_path / "cache"
    _synth(a, cache)
    cached = os.listdir(cache)
    assert cached, "the first run wrote nothing to the compilation cache"
    _synth(b, cache)
    for suffix in (".csv", ".json"):
        assert a.with_suffix(suffix).read_bytes() == b.with_suffix(suffix).read_bytes(), suffix
    assert len(a.read_bytes().splitlines()) > 100


def test_the_compilation_cache_is_moved_or_switched_off_by_its_variable(tmp_path):
    code = "import cvsjax, jax; cvsjax.preset; print(jax.config.jax_compilation_cache_dir)"
    assert _run(["-c", code], tmp_path / "here").strip() == str(tmp_path / "here")
    assert _run(["-c", code], "off").strip() == "None"
