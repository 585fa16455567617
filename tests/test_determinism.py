"""Determinism: the same command with the same seed, run twice in fresh processes, writes
bit-identical files (simulation, noise and file writing; the sweep's kill/resume test in
test_cohort.py checks the same of cohorts). The first run starts from an empty
compilation cache and fills it, the second loads from it: results do not depend on
whether the cache was warm. On the XLA integrator (CVSJAX_INTEGRATOR=rodas4) the second run
traces none of the exported functions (cvsjax.solve.jitcache) and compiles nothing: every
executable comes from the cache. On the native one (the CPU's default) a program that holds
the integrator's callback is compiled again in each process, to the same bytes. The first
synth keeps every core (the default), the second runs on one (CVSJAX_ONE_CORE=1):
results do not depend on that either."""

import json
import os
import subprocess
import sys

# Runs the command line in this process and prints, as the last line, what came from the
# caches: JAX's compilation cache events and cvsjax.solve.jitcache's counts.
_COUNTING = """
import json, os, sys
import jax
events = {}
def count(event, **_):
    events[event] = events.get(event, 0) + 1
jax.monitoring.register_event_listener(count)
from cvsjax import cli
from cvsjax.solve import jitcache
rc = cli.main(sys.argv[1:], pin=True)  # as the cvsjax program runs it
print(json.dumps({"rc": rc, "events": events, "exports": jitcache.stats(),
                  "cores": sorted(os.sched_getaffinity(0))}))
"""


XLA = {"CVSJAX_INTEGRATOR": "rodas4"}
"""The environment of a run on the XLA integrator."""


def _run(args, cache, timeout=600, **variables):
    env = dict(os.environ, CVSJAX_CACHE_DIR=str(cache), **variables)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    run = subprocess.run([sys.executable, *args], capture_output=True, text=True,
                         timeout=timeout, env=env)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    return run.stdout


def _synth(out, cache, **variables):
    return _counted(["synth", "--preset", "imi", "--set", "dc=0.25",
                     "--signals", "P_lv,P_ao,Q_mt,A_mt", "--noise", "0.02", "--rate", "250",
                     "--beats", "2", "--seed", "7", "--out", str(out)], cache,
                    **variables)[0]  # fmt: skip


def test_same_seed_same_bytes_from_a_cold_and_a_warm_compilation_cache(tmp_path):
    a, b, cache = tmp_path / "a" / "p.csv", tmp_path / "b" / "p.csv", tmp_path / "cache"
    cold = _synth(a, cache, **XLA)
    cached = os.listdir(cache)
    assert cached, "the first run wrote nothing to the compilation cache"
    assert sum(c["misses"] for c in cold["exports"].values()) > 0, cold
    warm = _synth(b, cache, CVSJAX_ONE_CORE="1", **XLA)
    assert sum(c["hits"] for c in warm["exports"].values()) > 0, warm  # loaded, not traced
    assert all(c["misses"] == 0 for c in warm["exports"].values()), warm
    assert warm["events"].get("/jax/compilation_cache/cache_misses", 0) == 0, warm["events"]
    every, one = cold["cores"], warm["cores"]
    assert every == sorted(os.sched_getaffinity(0)) and len(one) == 1 and one[0] in every
    for suffix in (".csv", ".json"):
        assert a.with_suffix(suffix).read_bytes() == b.with_suffix(suffix).read_bytes(), suffix
    assert len(a.read_bytes().splitlines()) > 100


def test_the_compilation_cache_is_moved_or_switched_off_by_its_variable(tmp_path):
    code = "import cvsjax, jax; cvsjax.preset; print(jax.config.jax_compilation_cache_dir)"
    assert _run(["-c", code], tmp_path / "here").strip() == str(tmp_path / "here")
    assert _run(["-c", code], "off").strip() == "None"


def _counted(args, cache, **variables):
    """Run `cvsjax ARGS` in a fresh process: (its cache counts and cores, stdout less their
    line)."""
    out = _run(["-c", _COUNTING, *args], cache, **variables).rstrip("\n").rsplit("\n", 1)
    counts = json.loads(out[-1])
    assert counts["rc"] == 0, counts
    return counts, out[0] if len(out) > 1 else ""


def test_a_warm_simulate_loads_its_traced_functions_and_compiles_nothing(tmp_path):
    """On the XLA integrator the second `cvsjax simulate` neither traces the Anderson loop
    nor compiles anything: every function comes from jitcache's exports and JAX's cache, and
    the files are the same."""
    cache = tmp_path / "cache"
    args = ["simulate", "--preset", "imi", "--out"]
    cold, _ = _counted([*args, str(tmp_path / "a")], cache, **XLA)
    assert cold["exports"]["anderson_loop"] == {"hits": 0, "misses": 1, "unexportable": 0}
    assert cold["events"].get("/jax/compilation_cache/cache_misses", 0) > 0
    warm, _ = _counted([*args, str(tmp_path / "b")], cache, **XLA)
    for name in ("anderson_loop", "signals_on_grid"):
        assert warm["exports"][name] == {"hits": 1, "misses": 0, "unexportable": 0}, name
    assert warm["events"].get("/jax/compilation_cache/cache_hits", 0) > 0
    assert warm["events"].get("/jax/compilation_cache/cache_misses", 0) == 0, warm["events"]
    for name in ("trace.csv", "metrics.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_a_native_simulate_writes_the_same_bytes_in_every_process(tmp_path):
    """On the default (native) integrator the Anderson loop holds a callback, which JAX's
    cache does not keep (unexportable, compiled again), and the files are the same."""
    cache = tmp_path / "cache"
    args = ["simulate", "--preset", "imi", "--out"]
    runs = [_counted([*args, str(tmp_path / k)], cache)[0] for k in "ab"]
    for counts in runs:
        assert counts["exports"]["anderson_loop"]["unexportable"] == 1, counts
    for name in ("trace.csv", "metrics.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_pinning_keeps_the_process_on_one_core_even_after_jax_started():
    """`pin_to_one_core` in a fresh process that has already computed: the process keeps to
    the returned core, which is one it was allowed, and JAX still computes there."""
    code = (
        "import os, jax.numpy as jnp, cvsjax\n"
        "allowed = os.sched_getaffinity(0)\n"
        "x = float(jnp.sum(jnp.arange(4.0)))\n"
        "core = cvsjax.pin_to_one_core()\n"
        "assert core in allowed and os.sched_getaffinity(0) == {core}, (core, allowed)\n"
        "assert float(jnp.sum(jnp.arange(4.0) ** 2)) == 14.0 and x == 6.0\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
