"""Shared fixtures: float64 first, and steady states computed once per test run; the
compiled-executable guard that keeps one long pytest process under Linux's map limit."""

import jax

jax.config.update("jax_enable_x64", True)

import gc  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402

import cvsjax  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))  # reference_scipy


class SteadyStates:
    """`steady(preset, law)` -> Solution at the default tolerances, computed once."""

    def __init__(self):
        self._cache = {}

    def __call__(self, preset: str, law: str = "exact"):
        key = (preset, law)
        if key not in self._cache:
            self._cache[key] = cvsjax.simulate(cvsjax.preset(preset), valve_law=law)
        return self._cache[key]


@pytest.fixture(scope="session")
def steady():
    return SteadyStates()


def _memory_maps() -> tuple[int, int] | None:
    """(mappings this process holds, the kernel's limit vm.max_map_count), or None off Linux."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            limit = int(f.read())
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f), limit
    except (OSError, ValueError):
        return None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_executables():
    """After a module, drop JAX's compiled executables when the process holds more than
    half of vm.max_map_count memory maps. Each XLA CPU executable maps ~18 regions; the
    whole suite compiles a few thousand in one process, and at the limit (65530 here) the
    next compilation segfaulted (CI, in tests/test_simulate.py). Clearing costs the
    next module a recompilation, so it happens only when needed (a few times a run)."""
    yield
    maps = _memory_maps()
    if maps is not None and maps[0] > maps[1] // 2:
        jax.clear_caches()
        gc.collect()
