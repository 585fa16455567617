import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cvsjax
from cvsjax import heart, smoothing, valves
from cvsjax.model import IDX, VOLUME_IDX, apply_switches, modes_from_state
from cvsjax.model import vector_field as _vector_field

vector_field = jax.jit(_vector_field, static_argnums=(3,))
modes_from_state = jax.jit(modes_from_state)


def test_septum_is_solved_to_round_off_with_exact_derivative():
    p = cvsjax.preset("healthy")
    for v_lv, v_rv, e in [(120.0, 110.0, 0.0029), (60.0, 60.0, 1.0), (90.0, 130.0, 0.4)]:
        s = heart.septum_volume(v_lv, v_rv, e, p)
        lhs = heart.wall_pressure(s, e, p, "spt")
        rhs = heart.wall_pressure(v_lv - s, e, p, "lvf") - heart.wall_pressure(
            v_rv + s, e, p, "rvf"
        )
        assert abs(float(lhs - rhs)) < 1e-12 * (1 + abs(float(lhs)))
        g = jax.grad(heart.septum_volume, argnums=(0, 1, 2))(v_lv, v_rv, e, p)
        h = 1e-5
        fd = [
            (heart.septum_volume(v_lv + h, v_rv, e, p) - heart.septum_volume(v_lv - h, v_rv, e, p))
            / (2 * h),
            (heart.septum_volume(v_lv, v_rv + h, e, p) - heart.septum_volume(v_lv, v_rv - h, e, p))
            / (2 * h),
            (heart.septum_volume(v_lv, v_rv, e + h, p) - heart.septum_volume(v_lv, v_rv, e - h, p))
            / (2 * h),
        ]
        np.testing.assert_allclose(np.array(g), np.array(fd), rtol=1e-6, atol=1e-9)


def test_driver_is_the_literal_gaussian():
    p = cvsjax.preset("healthy")
    assert float(heart.driver(0.0, p)) == pytest.approx(np.exp(-80 * 0.27**2))  # 0.0029, not 0
    assert float(heart.driver_mod(1.27, p)) == pytest.approx(1.0)


@pytest.mark.parametrize("width", [1.0, 0.1, 0.01])
def test_surrogates_tend_to_the_exact_law(width):
    x = jnp.array([-3.0, -0.5, 0.5, 3.0])
    err_step = jnp.max(jnp.abs(smoothing.step(x, width) - (x > 0)))
    err_pos = jnp.max(jnp.abs(smoothing.positive_part(x, width) - jnp.maximum(x, 0)))
    assert float(err_pos) <= width * np.log(2) + 1e-15
    assert float(err_step) <= 0.5 * (1 - np.tanh(0.5 / width)) + 1e-15
    a, b = jnp.array([0.0, 0.0, 1.0, 1.0]), jnp.array([0.0, 1.0, 0.0, 1.0])
    np.testing.assert_array_equal(smoothing.or_gate(a, b), [0, 1, 1, 1])


def _states(preset, n=20, seed=0):
    p = cvsjax.preset(preset)
    y0 = np.asarray(cvsjax.initial_state(p))
    rng = np.random.default_rng(seed)
    ys = y0 * (1 + 0.2 * rng.uniform(-1, 1, (n, 12)))
    ys[:, [1, 3, 6, 8]] = rng.uniform(-50, 400, (n, 4))
    ys[:, 10] = rng.uniform(float(p.dc), float(p.Amax), n)
    ys[:, 11] = rng.uniform(-20, 20, n)
    return p, ys, rng.uniform(0, float(p.period), n)


@pytest.mark.parametrize("preset", ["healthy_heaviside", "imi"])
@pytest.mark.parametrize("law", ["smooth", "exact"])
def test_volume_derivatives_sum_to_zero(preset, law):
    p, ys, ts = _states(preset)
    for t, y in zip(ts, ys):
        modes = modes_from_state(t, jnp.asarray(y), p)
        dy = vector_field(t, jnp.asarray(y), p, law, cvsjax.Smoothing(), modes)
        total = float(jnp.sum(dy[jnp.array(VOLUME_IDX)]))
        assert abs(total) < 1e-10 * float(jnp.max(jnp.abs(dy)))


def test_smooth_vector_field_tends_to_exact_away_from_switches():
    p, ys, ts = _states("imi", n=40, seed=1)
    errors = []
    for w in [10.0, 1.0, 0.1]:
        sm = cvsjax.Smoothing(pressure=w, flow=w, area=w * 1e-2, relax=1e-3)
        err = 0.0
        for t, y in zip(ts, ys):
            y = jnp.asarray(y)
            modes = modes_from_state(t, y, p)
            exact = vector_field(t, y, p, "exact", None, modes)
            smooth = vector_field(t, y, p, "smooth", sm)
            err = max(err, float(jnp.max(jnp.abs(smooth - exact) / (jnp.abs(exact) + 1.0))))
        errors.append(err)
    assert errors[0] > errors[1] > errors[2]
    assert errors[0] > 1e-3 and errors[2] < 1e-6


def test_mitral_resistance_forms():
    p = cvsjax.preset("healthy")
    r, ell = valves.mitral_resistance_inertance(p.Amax - p.eps, p)
    assert float(r) == pytest.approx(float(p.R_mt)) and float(ell) == pytest.approx(float(p.L_mt))
    q = cvsjax.with_values(p, rl_form="poiseuille")
    r1, l1 = valves.mitral_resistance_inertance(1.0 - q.eps, q)  # A + eps = 1 cm^2 = 1e-4 m^2
    # 8 pi mu l / A^2 = 8 pi 0.004 0.01 / 1e-8 Pa s/m^3; rho l / A = 1060 0.01 / 1e-4 Pa s^2/m^3
    assert float(r1) == pytest.approx(8 * np.pi * 0.004 * 0.01 / 1e-8 / 1.33322e8)
    assert float(l1) == pytest.approx(1060 * 0.01 / 1e-4 / 1.33322e8)


def test_switches_reset_flow_and_freeze_aperture():
    p = cvsjax.preset("imi")
    y = jnp.asarray(cvsjax.initial_state(p)).at[IDX["A_mt"]].set(0.19).at[IDX["dA_mt"]].set(-5.0)
    y = y.at[IDX["Q_av"]].set(-1e-9)
    modes = jnp.ones(4)
    switch = jnp.array([True, True, False, False])
    y2, m2 = apply_switches(y, modes, switch, p)
    assert float(y2[IDX["A_mt"]]) == 0.2 and float(y2[IDX["dA_mt"]]) == 0.0
    assert float(y2[IDX["Q_av"]]) == 0.0
    np.testing.assert_array_equal(m2, [0, 0, 1, 1])


def test_a_septum_solve_that_does_not_converge_is_nan_not_wrong(monkeypatch):
    p = cvsjax.preset("healthy")
    monkeypatch.setattr(heart, "SEPTUM_MAX_ITER", 1)  # one Newton step from V0_spt: not there
    s = heart.septum_volume(120.0, 110.0, 0.5, p)
    assert np.isnan(float(s))
    monkeypatch.setattr(heart, "SEPTUM_MAX_ITER", 60)
    assert np.isfinite(float(heart.septum_volume(120.0, 110.0, 0.5, p)))
