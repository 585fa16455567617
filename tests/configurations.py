"""The presets by configuration, for tests parametrized over them (imported by the tests;
tests/conftest.py puts this folder on sys.path).

The default suite runs a test of a property on one preset of each configuration; the
model family's other presets run in the slow suite (`slow_beyond`), so that seven presets
do not multiply every parametrized test's cost."""

import pytest

import cvsjax

PAPER_PRESETS = ("smith2004", "healthy_heaviside", "healthy", "imi")
"""The presets of the paper's model (MODEL.md section 8), unchanged by the model family."""
FAMILY_PRESETS = tuple(p for p in cvsjax.PRESETS if p not in PAPER_PRESETS)
"""The model family's presets (MODEL.md 11): healthy_atria, imi_atria, healthy_dynamic_valves."""
ONE_PER_CONFIGURATION = ("healthy_heaviside", "imi", "imi_atria", "healthy_dynamic_valves")
"""A preset of each configuration: Heaviside mitral; aperture mitral; active atria (Paeme
mitral, Smith's law elsewhere); active atria and the aperture law on all four valves."""


def slow_beyond(default, presets=cvsjax.PRESETS):
    """`presets` as pytest parameters, those not in `default` marked slow."""
    return [p if p in default else pytest.param(p, marks=pytest.mark.slow) for p in presets]
