"""Determinism: the same command with the same seed, run twice in fresh processes, writes
bit-identical files (simulation, noise and file writing; the sweep's kill/resume test in
test_cohort.py checks the same of cohorts). The first run starts from an empty
compilation cache and fills it, the second loads from it: results do not depend on
whether the cache was warm. The first also keeps every core (CVSJAX_ONE_CORE=0), the
second runs on one (the command line's default): results do not depend on that either."""

import os
import subprocess
import sys


def _run(args, cache, timeout=600, **variables):
    env = dict(os.environ, CVSJAX_CACHE_DIR=str(cache), **variables)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    run = subprocess.run([sys.executable, *args], capture_output=True, text=True,
                         timeout=timeout, env=env)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


# the command line, then the cores this process may run on
SYNTH = ("import os, sys; from cvsjax.cli import main; rc = main(sys.argv[1:]); "
         "print(sorted(os.sched_getaffinity(0))); sys.exit(rc)")  # fmt: skip


def _synth(out, cache, **variables):
    """The cores the command ran on."""
    printed = _run(["-c", SYNTH, "synth", "--preset", "imi", "--set", "dc=0.25",
                    "--signals", "P_lv,P_ao,Q_mt,A_mt", "--noise", "0.02", "--rate", "250",
                    "--beats", "2", "--seed", "7", "--out", str(out)], cache,
                   **variables)  # fmt: skip
    return eval(printed.strip().splitlines()[-1])


def test_same_seed_same_bytes_from_a_cold_and_a_warm_compilation_cache(tmp_path):
    a, b, cache = tmp_path / "a" / "p.csv", tmp_path / "b" / "p.csv", tmp_path / "cache"
    every = _synth(a, cache, CVSJAX_ONE_CORE="0")
    cached = os.listdir(cache)
    assert cached, "the first run wrote nothing to the compilation cache"
    one = _synth(b, cache)
    assert every == sorted(os.sched_getaffinity(0)) and len(one) == 1 and one[0] in every
    for suffix in (".csv", ".json"):
        assert a.with_suffix(suffix).read_bytes() == b.with_suffix(suffix).read_bytes(), suffix
    assert len(a.read_bytes().splitlines()) > 100


def test_the_compilation_cache_is_moved_or_switched_off_by_its_variable(tmp_path):
    code = "import cvsjax, jax; cvsjax.preset; print(jax.config.jax_compilation_cache_dir)"
    assert _run(["-c", code], tmp_path / "here").strip() == str(tmp_path / "here")
    assert _run(["-c", code], "off").strip() == "None"


def test_pinning_after_jax_started_is_refused():
    """XLA sizes its thread pool when its backend starts: pinning later would not help, so
    `pin_to_one_core` leaves the process as it is (this one has started JAX)."""
    import jax.numpy as jnp

    import cvsjax

    jnp.zeros(1).block_until_ready()
    before = os.sched_getaffinity(0)
    assert cvsjax.pin_to_one_core() is None and os.sched_getaffinity(0) == before
