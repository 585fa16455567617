"""The native integrator (cvsjax/solve/native.py, numba; `cvsjax.NativeRodas4`) computes cvsjax's
smooth law: the same right-hand side to 1e-11 and Jacobian to 1e-6 (relative to the size of
each rate's terms) on every configuration, the same beat as the XLA Rodas4 (same steps, the
end state to 1e-8) on every configuration, and the same steady states; inside jit, vmap and
derivatives. Its speed is measured in benchmarks/bench_native.py only."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("numba", reason="the native integrator needs numba: pip install -e '.[native]'")

from configurations import slow_beyond  # noqa: E402

import cvsjax  # noqa: E402
from cvsjax.model.equations import vector_field  # noqa: E402
from cvsjax.model.layout import layout_of  # noqa: E402
from cvsjax.model.options import VALVES  # noqa: E402
from cvsjax.model.valves import law_of  # noqa: E402
from cvsjax.solve import native  # noqa: E402
from cvsjax.solve.integrate import beat  # noqa: E402

NATIVE_PRESETS = tuple(
    name for name in cvsjax.PRESETS
    if all(law_of(cvsjax.preset(name), v).native_code is not None for v in VALVES)
)  # fmt: skip
"""The presets whose valve laws the native kernel covers (every registered law's)."""
CONFIGURATIONS = {
    **{name: {} for name in NATIVE_PRESETS},
    "imi_poiseuille": {"rl_form": "poiseuille"},
    "healthy_dynamic_valves_amax": {"aperture_stop": "amax"},
}
BASE = {"imi_poiseuille": "imi", "healthy_dynamic_valves_amax": "healthy_dynamic_valves"}


def _params(name):
    return cvsjax.with_values(cvsjax.preset(BASE.get(name, name)), **CONFIGURATIONS[name])


def _states(params):
    """Six (tau, y) of one smooth beat from the start state: valves open and closed (the XLA
    Rodas4's beat, whatever the default integrator)."""
    b = beat(params, cvsjax.initial_state(params), valve_law="smooth", n_points=6,
             solver=cvsjax.Rodas4())  # fmt: skip
    return list(zip(np.asarray(b.ts), np.asarray(b.trace)))


@pytest.mark.parametrize("name", list(CONFIGURATIONS))
def test_rhs_and_jacobian_equal_cvsjax(name):
    params = _params(name)
    model = native.Model(params.to_dict())
    assert model.names == layout_of(params).names
    smoothing = cvsjax.Smoothing()
    field = jax.jit(lambda t, y: vector_field(t, y, params, "smooth", smoothing))
    jac = jax.jit(jax.jacfwd(lambda ty: vector_field(ty[0], ty[1:], params, "smooth", smoothing)))
    kinds = [[i for i, n in enumerate(model.names) if n.split("_")[0] == k]
             for k in ("V", "Q", "A", "dA")]  # fmt: skip
    for tau, y in _states(params):
        f_ref = np.asarray(field(tau, y))
        j_ref = np.asarray(jac(np.concatenate([[tau], y])))
        f, j = native.rhs(model, tau, y), native.jacobian(model, tau, y)
        x = np.abs(np.concatenate([[tau], y])) + 1.0
        # the size of each rate: the larger of its terms, |df/dy| (|y| + 1) (a flow's rate
        # (dP - R Q) / L is ~1e6 ml/s^2 per 100 mmHg: the septum's round-off in P_lv, times
        # 1 / L), and the largest rate of its unit (a closed valve's gate 0.5 (1 + tanh) ~
        # 1e-9 keeps ~7 digits, and XLA's tanh is not libm's to the last bit)
        size = np.abs(j_ref) @ x
        for rows in filter(None, kinds):
            size[rows] = np.maximum(size[rows], np.max(np.abs(f_ref[rows])))
        assert np.max(np.abs(f - f_ref) / (size + 1e-300)) < 1e-11, (tau, f - f_ref)
        # the Jacobian as it acts on the state, on the same scale; 1e-6, because a nearly
        # closed gate's derivative 0.5 (1 + tanh) (1 - tanh) / w carries that round-off
        # (measured up to 4e-8); it only sets Rodas4's W, not the solution
        assert np.max((np.abs(j - j_ref) @ x) / (size + 1e-300)) < 1e-6, tau


@pytest.mark.parametrize("name", ["imi", pytest.param("healthy", marks=pytest.mark.slow)])
def test_brute_force_steady_state_equals_cvsjax(name):
    """The same Rodas4 beat map, beat by beat to a change < 1e-6: the same beats and state."""
    params = _params(name)
    model = native.Model(params.to_dict())
    y0 = np.asarray(cvsjax.initial_state(params))
    np.testing.assert_array_equal(y0, np.asarray(cvsjax.initial_state(params)))
    solver = cvsjax.Rodas4(rtol=1e-6, atol=1e-6)
    sol = cvsjax.simulate(params, method="brute", tol=1e-6, solver=solver, n_points=2)
    y, beats, _, converged = native.steady_state_brute(model, y0, tol=1e-6)
    assert converged and sol.result == "converged"
    assert beats == sol.beats
    np.testing.assert_allclose(y, np.asarray(sol.y_start), rtol=0, atol=1e-7)
    assert abs(np.sum(y[model.volume_idx]) - params.V_total) < 1e-9 * float(params.V_total)


@pytest.mark.parametrize("name", ["imi_atria", "healthy_dynamic_valves_amax"])
def test_cvode_beat_is_the_native_rodas4_beat(name):
    """The benchmarks' CVODE baseline (a BDF method, SUNDIALS' own step control) and the
    native Rodas4 integrate the same equations: from the start state at rtol 1e-10 their
    y(T) agree to 2e-6 relative, and blood volume is conserved. (Rodas4 at 1e-11 is within
    1e-10 of itself at 1e-12; CVODE's distance to it shrinks with its rtol, measured on the
    aperture valves 1.8e-5, 5.1e-7, 1.7e-7, 2.1e-8 at 1e-9 to 1e-12, largest on an
    aperture's velocity dA.)"""
    pytest.importorskip("sksundae", reason="the CVODE baseline needs scikit-sundae: '.[bench]'")
    params = _params(name)
    model = native.Model(params.to_dict())
    y0 = np.asarray(cvsjax.initial_state(params))
    ref, _, ok = native.beat(model, y0, 1e-11, 1e-11, max_steps=10**6)
    y, steps, evaluations, ok_cvode = native.beat_cvode(model, y0, 1e-10, 1e-10)
    assert ok and ok_cvode and evaluations >= steps > 100
    err = np.abs(y - ref) / (np.abs(ref) + model.scale)
    assert err.max() < 2e-6, (err.max(), model.names[int(np.argmax(err))])
    assert abs(np.sum(y[model.volume_idx]) - params.V_total) < 1e-8 * float(params.V_total)


NATIVE_DEFAULT = ("imi_atria", "healthy_dynamic_valves_amax")
"""The configurations of the default suite's native-beat test: the aperture mitral with
atria, the aperture law on every valve with its stop. The rest (the Heaviside mitral, the
Poiseuille R/L form, ...) run under -m slow: the default suite was at its 25 minutes."""


@pytest.mark.parametrize("name", slow_beyond(NATIVE_DEFAULT, list(CONFIGURATIONS)))
def test_native_beat_is_the_xla_beat(name):
    """NativeRodas4 against Rodas4 from the start state (far from periodic), at rtol 1e-9:
    y(T) and the saved trace within 1e-8, attempted steps within 0.2 %. (The LU's round-off
    against the Gauss-Jordan inverse's moves a controller decision now and then: at rtol 1e-6
    the two differ by up to 1.3e-5, measured, as any two step sequences do.)"""
    params = _params(name)
    y0 = cvsjax.initial_state(params)
    tight = dict(rtol=1e-9, atol=1e-9)
    a = beat(params, y0, solver=cvsjax.NativeRodas4(**tight), n_points=201)
    b = beat(params, y0, solver=cvsjax.Rodas4(**tight), n_points=201)
    assert bool(a.ok) and bool(b.ok)
    assert abs(int(a.steps) - int(b.steps)) <= 2e-3 * int(b.steps), (int(a.steps), int(b.steps))
    scale = np.asarray(layout_of(params).scale)
    end = np.abs(np.asarray(a.y_end - b.y_end)) / (np.abs(np.asarray(b.y_end)) + scale)
    trace = np.abs(np.asarray(a.trace - b.trace)) / (np.ptp(np.asarray(b.trace), axis=0) + scale)
    assert end.max() < 1e-8 and trace.max() < 1e-8, (end.max(), trace.max())


@pytest.fixture(scope="module")
def imi_steady_states():
    p = cvsjax.preset("imi")
    return p, [cvsjax.simulate(p, solver=s) for s in (cvsjax.NativeRodas4(), cvsjax.Rodas4())]


def test_native_steady_state_is_the_xla_one(imi_steady_states):
    p, sols = imi_steady_states
    a, b = sols
    assert a.result == b.result == "converged"
    scale = np.asarray(layout_of(p).scale)
    assert np.max(np.abs(a.y_start - b.y_start) / (np.abs(b.y_start) + scale)) < 1e-6
    ma, mb = cvsjax.metrics(a), cvsjax.metrics(b)
    for name in ("EDV", "ESV", "regurgitant_fraction", "P_ao_sys", "Q_mt_peak"):
        assert ma[name] == pytest.approx(mb[name], rel=1e-6), name


def test_vmapped_native_lanes_are_each_their_own_beat():
    """Eight parameter sets in one vmapped call (split over the cores) equal one by one."""
    p = cvsjax.preset("imi")
    y0 = cvsjax.initial_state(p)

    def end(e, dc):
        q = cvsjax.with_values(p, Ees_lvf=e, dc=dc)
        return beat(q, y0, solver=cvsjax.NativeRodas4(), n_points=5).y_end

    es, dcs = jnp.linspace(2.0, 3.5, 8), jnp.linspace(0.05, 0.3, 8)
    lanes = jax.jit(jax.vmap(end))(es, dcs)
    nested = jax.jit(jax.vmap(jax.vmap(end, in_axes=(0, None)), in_axes=(None, 0)))(es[:2], dcs[:3])
    for k in (0, 3, 7):
        np.testing.assert_array_equal(lanes[k], end(es[k], dcs[k]))
    np.testing.assert_array_equal(nested[2, 1], end(es[1], dcs[2]))


def test_derivatives_are_the_xla_rodas4s(imi_steady_states):
    """grad through the steady state: the native beats' derivatives at the native fixed
    point, equal to Rodas4's derivatives to the fixed points' difference."""
    p, sols = imi_steady_states

    def esv(e, solver):
        return cvsjax.steady_state(cvsjax.with_values(p, Ees_lvf=e), solver=solver).y_start[2]

    d_native = jax.grad(esv)(2.8, cvsjax.NativeRodas4())
    d_xla = jax.grad(esv)(2.8, cvsjax.Rodas4())
    assert np.isfinite(d_native) and abs(d_native - d_xla) < 1e-4 * abs(d_xla), (d_native, d_xla)


DERIVATIVE_NAMES = ("Ees_lvf", "HR", "R_sys", "C")
"""Parameters whose derivatives the beat tests take (the LV wall, the beat's length, the
loop, the driver), with each configuration's own component parameters added."""


def _beat_outputs(params, names, solver, y0, ts):
    """(theta, y0, shift) -> y(T) and the states at ts + shift, flattened."""
    import dataclasses

    def outputs(theta, y, shift):
        q = dataclasses.replace(params, **{n: theta[i] for i, n in enumerate(names)})
        y1, ys = solver.smooth_beat(q, cvsjax.Smoothing(), y, ts + shift, None)[:2]
        return jnp.concatenate([y1, ys.ravel()])

    theta = jnp.array([float(getattr(params, n)) for n in names])
    return outputs, (theta, jnp.asarray(y0), 0.0)


def _own_names(params):
    """Each configuration's component parameters: the mitral's first law parameter, an
    atrial elastance with atria, an aortic law parameter when it has one."""
    names = list(law_of(params, "mt").parameter_rows("mt"))[:1]
    names += ["E_act_la"] if layout_of(params).group.chambers else []
    names += list(law_of(params, "av").parameter_rows("av"))[:1]
    return [n for n in names if float(getattr(params, n)) != 0.0]


@pytest.mark.parametrize("name", slow_beyond(NATIVE_DEFAULT, list(CONFIGURATIONS)))
def test_native_beat_derivatives_are_the_xla_rodas4s(name):
    """jacfwd of a beat's end state and samples with respect to parameters, the start state
    and the sample times: NativeRodas4's own tangents against Rodas4's (both the exact
    derivative of the discrete steps, the steps held), column by column within 5e-5 of the
    column's size: the two step sequences differ by round-off (measured: below 2e-5 on most
    configurations, 3.6e-5 on healthy_mynard's HR column, 3.2e-5 on imi_poiseuille's start
    state)."""
    params = _params(name)
    sol = cvsjax.simulate(params, solver=cvsjax.NativeRodas4(), max_beats=30)
    names = [*DERIVATIVE_NAMES, *_own_names(params)]
    ts = jnp.linspace(0.0, float(params.period), 12)[1:-1]
    jac = {}
    for solver in (cvsjax.NativeRodas4(rtol=1e-8, atol=1e-8), cvsjax.Rodas4(rtol=1e-8, atol=1e-8)):
        fn, args = _beat_outputs(params, names, solver, sol.y_start, ts)
        jac[type(solver).__name__] = jax.jit(jax.jacfwd(fn, argnums=(0, 1, 2)))(*args)
    for which, a, b in zip(("parameters", "y0", "shift"), jac["NativeRodas4"], jac["Rodas4"]):
        a, b = np.asarray(a).reshape(len(a), -1), np.asarray(b).reshape(len(b), -1)
        err = np.max(np.abs(a - b), axis=0) / (np.max(np.abs(b), axis=0) + 1e-12)
        assert err.max() < 5e-5, (which, err)


UNEXPLAINED_FD_GAP = pytest.mark.xfail(
    strict=True,
    reason="healthy_dynamic_valves: the tangents (equal to the XLA Rodas4's, test above) differ "
    "from central differences by a quarter of their scale; not yet explained (a guess, not "
    "checked: the area floor of regularised_area, a kink, touched by a closed valve with dc 0)",
)


@pytest.mark.parametrize("preset", [
    pytest.param(p, marks=([] if p == "imi_atria" else [pytest.mark.slow])
                 + ([UNEXPLAINED_FD_GAP] if p == "healthy_dynamic_valves" else []))
    for p in cvsjax.PRESETS
])  # fmt: skip
def test_native_beat_derivatives_are_central_differences(preset):
    """The native tangents of a beat against central differences of the native beat itself
    at rtol 1e-11 (step 1e-4 relative: the steps' noise ~1e-7 of the derivative), along a
    parameter and along the start state; every preset under -m slow."""
    params = cvsjax.preset(preset)
    sol = cvsjax.simulate(params, solver=cvsjax.NativeRodas4(), max_beats=30)
    ts = jnp.linspace(0.0, float(params.period), 6)[1:-1]
    solver = cvsjax.NativeRodas4(rtol=1e-11, atol=1e-11)
    fn, (theta, y0, shift) = _beat_outputs(params, ("Ees_lvf", "B"), solver, sol.y_start, ts)
    fn = jax.jit(fn)
    direction = (jnp.array([0.3, -0.2]) * theta, 0.01 * y0)
    _, tangent = jax.jit(lambda t, y: jax.jvp(lambda a, b: fn(a, b, shift), (t, y), direction))(
        theta, y0
    )
    h = 1e-4
    central = (fn(theta + h * direction[0], y0 + h * direction[1], shift)
               - fn(theta - h * direction[0], y0 - h * direction[1], shift)) / (2 * h)  # fmt: skip
    scale = np.max(np.abs(np.asarray(central)))
    assert np.max(np.abs(np.asarray(tangent - central))) < 1e-5 * scale


def test_reverse_mode_through_a_native_beat_is_its_forward_mode():
    """jax.grad through one native beat (its derivative rule is linear in the tangents, so
    it transposes) equals jacfwd, with respect to parameters and the sample times."""
    params = cvsjax.preset("imi")
    ts = jnp.linspace(0.0, float(params.period), 8)[1:-1]
    fn, args = _beat_outputs(params, ("Ees_lvf", "Ks"), cvsjax.NativeRodas4(),
                             cvsjax.initial_state(params), ts)  # fmt: skip
    weights = jnp.linspace(-1.0, 1.0, fn(*args).shape[0])

    def loss(theta, shift):
        return jnp.dot(weights, fn(theta, args[1], shift))

    backward = jax.jit(jax.grad(loss, argnums=(0, 1)))(args[0], 0.01)
    forward = jax.jit(jax.jacfwd(loss, argnums=(0, 1)))(args[0], 0.01)
    for b, f in zip(backward, forward):
        np.testing.assert_allclose(np.asarray(b), np.asarray(f), rtol=1e-12, atol=1e-12)


def test_a_batch_differentiated_without_vmap_is_refused():
    """Native derivatives take one member's scalar parameters: a batched leaf is refused with
    its name, and the member's derivative vmapped is the way to take a batch's."""
    params = cvsjax.preset("imi")
    y0 = cvsjax.initial_state(params)

    def y_end(ees):
        p = eqx.tree_at(lambda q: q.Ees_lvf, params, ees)
        return beat(p, jnp.stack([y0, y0]), solver=cvsjax.NativeRodas4(), n_points=5).y_end

    with pytest.raises(ValueError, match=r"params.Ees_lvf has shape \(2,\), expected a scalar"):
        jax.jvp(y_end, (jnp.array([1.4, 1.5]),), (jnp.ones(2),))


def test_the_exact_law_refuses_native_rodas4():
    with pytest.raises(ValueError, match="NativeRodas4 runs the smooth valve law only"):
        cvsjax.simulate(cvsjax.preset("imi"), valve_law="exact", solver=cvsjax.NativeRodas4())


def test_a_batch_integrates_only_the_lanes_that_changed(monkeypatch):
    """In a vmapped call, lanes bit for bit those of the last batched call come from it (a
    converged lane of a vmapped steady-state loop), lanes equal to each other are integrated
    once, the others are integrated; a single beat is always integrated. The answers equal
    fresh integrations."""
    p = cvsjax.preset("imi")
    y0 = cvsjax.initial_state(p)
    integrated = []
    run = native._run_lanes
    monkeypatch.setattr(native, "_run_lanes",
                        lambda cfg, ms, inputs, out: (integrated.append(inputs[0].shape[0]),
                                                      run(cfg, ms, inputs, out)))  # fmt: skip

    def end(e):
        return beat(cvsjax.with_values(p, Ees_lvf=e), y0, solver=cvsjax.NativeRodas4(),
                    n_points=3).y_end  # fmt: skip

    lanes = jax.jit(jax.vmap(end))
    first = lanes(jnp.array([2.0, 2.5, 3.0]))
    second = lanes(jnp.array([2.0, 2.6, 3.0]))
    single = [jax.jit(end)(e) for e in (2.6, 2.6, 2.7)]
    third = lanes(jnp.array([2.7, 2.7, 3.0]))
    assert integrated == [3, 1, 1, 1, 1, 1]
    np.testing.assert_array_equal(second[0], first[0])
    np.testing.assert_array_equal(second[1], single[0])
    np.testing.assert_array_equal(single[0], single[1])
    np.testing.assert_array_equal(third[0], single[2])
    np.testing.assert_array_equal(third[1], single[2])
    np.testing.assert_array_equal(third[2], first[2])


def test_the_command_line_simulates_on_the_native_integrator(imi_steady_states, tmp_path):
    """`cvsjax simulate --integrator native`: the metrics of simulate on NativeRodas4."""
    from cvsjax.cli import main

    _, (sol, _) = imi_steady_states
    assert main(["simulate", "--preset", "imi", "--integrator", "native", "--out",
                 str(tmp_path)]) == 0  # fmt: skip
    written = json.loads((tmp_path / "metrics.json").read_text())
    expected = cvsjax.metrics(sol)
    for name in ("EDV", "ESV", "regurgitant_fraction", "P_ao_sys"):
        assert written[name] == pytest.approx(expected[name], rel=1e-9), name


def test_the_integrator_switch_chooses_the_smooth_laws_default(monkeypatch):
    """CVSJAX_INTEGRATOR picks the smooth law's default integrator for every caller without a
    solver (unset: NativeRodas4 on this CPU, numba installed); the exact law keeps Rodas4
    (events); a wrong value is a clear error."""
    from cvsjax.solve import solver
    from cvsjax.solve.solver import INTEGRATOR_ENV, default_solver

    monkeypatch.delenv(INTEGRATOR_ENV, raising=False)
    assert type(default_solver("smooth")) is cvsjax.NativeRodas4
    monkeypatch.setenv(INTEGRATOR_ENV, "rodas4")
    assert type(default_solver("smooth")) is cvsjax.Rodas4
    monkeypatch.delenv(INTEGRATOR_ENV)
    monkeypatch.setattr(solver.jax, "default_backend", lambda: "gpu")
    assert type(default_solver("smooth")) is cvsjax.Rodas4  # an accelerator stays in XLA
    monkeypatch.undo()
    monkeypatch.setenv(INTEGRATOR_ENV, "native")
    assert type(default_solver("smooth")) is cvsjax.NativeRodas4
    assert type(default_solver("exact")) is cvsjax.Rodas4
    monkeypatch.setenv(INTEGRATOR_ENV, "fast")
    with pytest.raises(ValueError, match="CVSJAX_INTEGRATOR = 'fast': expected one of rodas4"):
        default_solver("smooth")
