"""Shared fixtures: float64 first, and steady states computed once per session."""

import jax

jax.config.update("jax_enable_x64", True)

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
