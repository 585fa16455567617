import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configurations import ONE_PER_CONFIGURATION

import cvsjax
from cvsjax.model import equations, heart, smoothing, valves
from cvsjax.model.chambers.active_atria import atrial_activation
from cvsjax.model.equations import IDX, apply_switches, modes_from_state
from cvsjax.model.equations import vector_field as _vector_field
from cvsjax.model.layout import layout_of
from cvsjax.model.options import VALVES, valve_parameter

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
    """n random states of `preset`'s layout around its start (volumes +-20 %, flows of any
    sign, areas in [dc, Amax], area rates of any sign) and times in [0, T]."""
    p = cvsjax.preset(preset)
    lay = layout_of(p)
    y0 = np.asarray(cvsjax.initial_state(p))
    rng = np.random.default_rng(seed)
    ys = y0 * (1 + 0.2 * rng.uniform(-1, 1, (n, lay.n)))
    ys[:, [1, 3, 6, 8]] = rng.uniform(-50, 400, (n, 4))
    for v in VALVES:  # the aperture valves (the mitral in the paper's configurations)
        if f"A_{v}" in lay.idx:
            dc, amax = (float(getattr(p, valve_parameter(k, v))) for k in ("dc", "Amax"))
            ys[:, lay.idx[f"A_{v}"]] = rng.uniform(dc, amax, n)
            ys[:, lay.idx[f"dA_{v}"]] = rng.uniform(-20, 20, n)
    return p, ys, rng.uniform(0, float(p.period), n)


@pytest.mark.parametrize("preset", ONE_PER_CONFIGURATION)
@pytest.mark.parametrize("law", ["smooth", "exact"])
def test_volume_derivatives_sum_to_zero(preset, law):
    p, ys, ts = _states(preset)
    volumes = jnp.array(layout_of(p).volume_idx)
    assert len(volumes) == (8 if p.atria == "active" else 6)
    for t, y in zip(ts, ys):
        modes = modes_from_state(t, jnp.asarray(y), p)
        dy = vector_field(t, jnp.asarray(y), p, law, cvsjax.Smoothing(), modes)
        total = float(jnp.sum(dy[volumes]))
        assert abs(total) < 1e-10 * float(jnp.max(jnp.abs(dy)))


def _wrapped_gaussian(tau, centre, width, period):
    """MODEL.md 11.1 written out: exp(-B d^2), d = ((tau - centre + T/2) mod T) - T/2."""
    d = np.mod(tau - centre + period / 2, period) - period / 2
    return np.exp(-width * d**2)


def test_atrial_equations_are_those_of_model_md_11_1():
    p = cvsjax.preset("healthy_atria")
    period, c, delay, b_a = (float(getattr(p, n)) for n in ("period", "C", "AV_delay", "B_a"))
    taus = np.linspace(0.0, period, 4001)
    a = np.asarray(atrial_activation(jnp.asarray(taus), p))
    np.testing.assert_allclose(a, _wrapped_gaussian(taus, c - delay, b_a, period), rtol=1e-13)
    # C - AV_delay = 0.02 s: the pulse straddles tau = 0, and it is the same at 0 and T
    assert c - delay == pytest.approx(0.02)
    assert float(a[0]) == pytest.approx(np.exp(-b_a * 0.02**2), rel=1e-13)  # 0.89, not ~0
    assert float(a[0]) == pytest.approx(float(a[-1]), rel=1e-12)
    # a longer delay puts the peak in the previous beat: at C - AV_delay mod T
    late = cvsjax.with_values(p, AV_delay=0.35)
    a_late = np.asarray(atrial_activation(jnp.asarray(taus), late))
    assert taus[np.argmax(a_late)] == pytest.approx(np.mod(c - 0.35, period), abs=taus[1])
    assert float(atrial_activation(np.mod(c - 0.35, period), late)) == pytest.approx(1.0)
    assert float(a_late[0]) == pytest.approx(float(a_late[-1]), rel=1e-12)
    # the ventricular driver is periodic with active atria, literal without (section 3)
    e = np.asarray(heart.driver(jnp.asarray(taus), p, layout_of(p).group.periodic_driver))
    np.testing.assert_allclose(e, _wrapped_gaussian(taus, c, float(p.B), period), rtol=1e-13)
    assert float(e[0]) == pytest.approx(float(e[-1]), rel=1e-12)
    paper = cvsjax.preset("healthy")
    periodic = layout_of(paper).group.periodic_driver
    e_paper = heart.driver(jnp.asarray([0.0, period]), paper, periodic)
    assert float(e_paper[0]) == pytest.approx(np.exp(-80 * 0.27**2))
    assert float(e_paper[1]) == pytest.approx(np.exp(-80 * 0.73**2))  # jumps at the boundary
    # P_la, P_ra, the venous flows and the valves' drops at random states
    lay = layout_of(p)
    _, ys, ts = _states("healthy_atria", n=10, seed=3)

    @jax.jit
    def at(t, y, q):
        s = equations.signals(t, y, q)
        return s, equations.pressure_drops(s, q)

    sig, drops = jax.vmap(at, in_axes=(0, 0, None))(jnp.asarray(ts), jnp.asarray(ys), p)
    a_t = _wrapped_gaussian(ts, c - delay, b_a, period)
    for x in ("la", "ra"):
        e_pass, e_act, v0 = (float(getattr(p, f"{n}_{x}")) for n in ("E_pass", "E_act", "V0"))
        p_ref = (e_pass + e_act * a_t) * (ys[:, lay.idx[f"V_{x}"]] - v0) + float(p.P_th)
        np.testing.assert_allclose(sig[f"P_{x}"], p_ref, rtol=1e-12, atol=1e-12)
    p_pu = float(p.E_pu) * ys[:, lay.idx["V_pu"]] + float(p.P_th)
    p_vc = float(p.E_vc) * ys[:, lay.idx["V_vc"]]
    np.testing.assert_allclose(sig["Q_pula"], (p_pu - sig["P_la"]) / float(p.R_pula), rtol=1e-12)
    np.testing.assert_allclose(sig["Q_vcra"], (p_vc - sig["P_ra"]) / float(p.R_vcra), rtol=1e-12)
    np.testing.assert_allclose(drops[0], sig["P_la"] - sig["P_lv"], rtol=1e-14)  # mitral
    np.testing.assert_allclose(drops[2], sig["P_ra"] - sig["P_rv"], rtol=1e-14)  # tricuspid
    # the atria are intrathoracic: P_th moves P_la one for one
    shifted = cvsjax.with_values(p, P_th=float(p.P_th) - 1.0)
    moved = jax.vmap(at, in_axes=(0, 0, None))(jnp.asarray(ts), jnp.asarray(ys), shifted)[0]
    np.testing.assert_allclose(moved["P_la"] - sig["P_la"], -1.0, rtol=1e-12)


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
