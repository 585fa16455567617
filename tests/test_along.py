"""The posterior along one parameter (identification.bayes.along_axis): on a curved, skewed toy
ridge whose marginal is known in closed form, and (slow) on the model without a measured aperture,
where the ridge dc/Amax = const is known and the marginal is checked by brute-force
quadrature of the log density."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification.bayes.along_axis import along, conditional_modes

BEND, WIDTH, SKEW = 0.8, 0.01, 0.5
"""The toy: log p(a, b) = -a^2/2 - (b - BEND a^2)^2 / (2 s(a)^2), s(a) = WIDTH exp(SKEW a).
Conditional on a, b is normal about BEND a^2 with sd s(a), so the marginal of a is
proportional to exp(-a^2/2) s(a): normal, mean SKEW, sd 1. Its mode is (0, 0), where the
Hessian gives the Laplace approximation N(0, 1) x N(0, WIDTH^2): mean off by SKEW sd."""


def _toy_log_p(z):
    a, b = z[0], z[1]
    s = WIDTH * jnp.exp(SKEW * a)
    return -0.5 * a**2 - 0.5 * ((b - BEND * a**2) / s) ** 2


_toy = jax.jit(jax.vmap(lambda z: (_toy_log_p(z), jax.grad(_toy_log_p)(z),
                                   -jax.hessian(_toy_log_p)(z))))  # fmt: skip


def _toy_evaluate(z, y):
    lp, g, info = (np.asarray(x) for x in _toy(jnp.asarray(z)))
    return lp, g, info, y, np.ones(len(z), bool)


TOY_MODEL = types.SimpleNamespace(
    labels=("a", "b"),
    noise_signals=(),
    problem=types.SimpleNamespace(names=()),  # no transforms: z is the value
    values=lambda z: {"a": np.asarray(z)[..., 0], "b": np.asarray(z)[..., 1]},
    units=lambda: {"a": "", "b": "cm^2"},
)


def test_conditional_modes_follow_a_curved_ridge_from_a_straight_start():
    a = np.linspace(-2, 2, 9)
    z0 = np.stack([a, np.zeros_like(a)], axis=1)  # the Laplace line b = 0: far off the ridge
    z, lp, log_det, _, converged, decrement = conditional_modes(
        _toy_evaluate, z0, np.zeros((9, 1)), 0, tol=1e-14
    )
    assert converged.all() and np.all(decrement < 1e-14)
    np.testing.assert_allclose(z[:, 0], a)  # the fixed coordinate never moves
    np.testing.assert_allclose(z[:, 1], BEND * a**2, atol=1e-9)
    np.testing.assert_allclose(log_det, -2 * np.log(WIDTH * np.exp(SKEW * a)), rtol=1e-12)


def test_along_gives_the_exact_marginal_where_laplace_misses_it():
    cov = np.diag([1.0, WIDTH**2])  # the Laplace approximation at the mode (0, 0)
    res = along(TOY_MODEL, "a", np.zeros(2), np.zeros(1), cov, span=7, points=141,
                evaluate=_toy_evaluate)  # fmt: skip
    x = res.values
    exact = np.exp(-0.5 * (x - SKEW) ** 2) / np.sqrt(2 * np.pi)
    np.testing.assert_allclose(res.density, exact, rtol=1e-3, atol=1e-6)
    laplace = np.exp(-0.5 * x**2) / np.sqrt(2 * np.pi)
    np.testing.assert_allclose(res.laplace_density, laplace, rtol=1e-3, atol=1e-6)
    mean, sd = res.moments()
    assert mean == pytest.approx(SKEW, abs=1e-3) and sd == pytest.approx(1.0, abs=1e-3)
    lo, hi = res.interval()
    assert lo == pytest.approx(SKEW - 1.959964, abs=0.01)
    assert hi == pytest.approx(SKEW + 1.959964, abs=0.01)
    assert res.interval(laplace=True)[1] == pytest.approx(1.959964, abs=0.01)
    assert "mean off by 0.50 sd" in res.departure(0.25)
    assert res.departure(0.6) is None
    off = (res.modes()["b"] - BEND * x**2) / (WIDTH * np.exp(SKEW * x))
    assert np.all(np.abs(off) < 0.05)  # within the tolerance: sqrt(DECREMENT_TOL) sds
    np.testing.assert_allclose(res.laplace_modes()["b"], 0.0)
    assert res.edge() < 1e-6


def test_a_grid_too_narrow_is_extended_past_its_ends():
    """From +-2 sds, 33 values (0.125 apart, 8 more at a time): the lower end goes on to -4
    (density e^-10 of its peak: below EDGE), the upper one to 5 (three extensions at most),
    and the density there is still the exact one."""
    res = along(TOY_MODEL, "a", np.zeros(2), np.zeros(1), np.diag([1.0, WIDTH**2]), span=2,
                evaluate=_toy_evaluate)  # fmt: skip
    x = res.values
    assert x[0] == pytest.approx(-4.0) and x[-1] == pytest.approx(5.0)
    np.testing.assert_allclose(np.diff(x), 0.125)
    exact = np.exp(-0.5 * (x - SKEW) ** 2)
    np.testing.assert_allclose(res.density / res.density.max(), exact / exact.max(), atol=1e-3)


def test_along_writes_its_grid_and_figure(tmp_path):
    from identification.bayes.along_axis import write

    res = along(TOY_MODEL, "a", np.zeros(2), np.zeros(1), np.diag([1.0, WIDTH**2]),
                evaluate=_toy_evaluate)  # fmt: skip
    draws = {"a": np.random.default_rng(0).normal(SKEW, 1, (2, 50)), "b": np.zeros((2, 50))}
    paths = write(res, tmp_path, draws=draws)
    assert open(paths["png"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    table = np.genfromtxt(paths["csv"], delimiter=",", names=True)
    assert table.dtype.names[:3] == ("a", "density", "laplace_density")
    np.testing.assert_allclose(table["density"], res.density, rtol=1e-9)
    np.testing.assert_allclose(table["b_mode"], res.modes()["b"], rtol=1e-9, atol=1e-15)


def test_along_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="'c' is not sampled"):
        along(TOY_MODEL, "c", np.zeros(2), np.zeros(1), np.eye(2), evaluate=_toy_evaluate)
    noisy = types.SimpleNamespace(**{**vars(TOY_MODEL), "noise_signals": ("P_lv",)})
    with pytest.raises(ValueError, match="free noise"):
        along(noisy, "a", np.zeros(2), np.zeros(1), np.eye(2), evaluate=_toy_evaluate)


# ------------------------------------------------------------------ the model (slow)


@pytest.fixture(scope="module")
def no_area(tmp_path_factory):
    """One beat of P_lv, P_pu and Q_mt (5 % noise, 250 Hz) of the imi preset, Amax and dc
    fitted (no shift), and their posterior along Amax on 9 values."""
    import cvsjax
    from cvsjax.io.data import load_csv
    from identification.bayes.along_axis import along
    from identification.bayes.posterior import start
    from identification.studies.synthetic import write_synthetic

    path = str(tmp_path_factory.mktemp("along") / "no_area.csv")
    write_synthetic(path, cvsjax.preset("imi"), signals=("P_lv", "P_pu", "Q_mt"), noise=0.05,
                    rate=250.0, beats=1, seed=3)  # fmt: skip
    model, _, z, y, cov = start(load_csv(path), cvsjax.preset("imi"), ("Amax", "dc"),
                                progress=False, fit_shift=False)  # fmt: skip
    return model, along(model, "Amax", z, y, cov, span=3, points=9)


@pytest.mark.slow
def test_the_modes_keep_the_ratio_the_data_fix(no_area):
    """Without the aperture the pressures and flow fix dc/Amax (the profile likelihood of
    tests/test_identifiability.py): the conditional modes keep one ratio within 2 % over
    more than a factor 4 of Amax (measured 1.4 % at the far end of the extended grid, 0.6 %
    over the first 9 values), where the Laplace line's ratio moves by over 10 %."""
    _, res = no_area
    # the grid may run on past dc's bound (dc = 1), where no mode exists and no density is
    ok = res.converged
    assert ok[res.density > 1e-6 * res.density.max()].all(), res.decrement
    modes = {n: v[ok] for n, v in res.modes().items()}
    ratio = modes["dc"] / modes["Amax"]
    np.testing.assert_allclose(ratio, np.median(ratio), rtol=2e-2)
    assert modes["Amax"][-1] / modes["Amax"][0] > 4
    lap = {n: v[ok] for n, v in res.laplace_modes().items()}
    bend = lap["dc"] / lap["Amax"]  # the Laplace line is straight in (ln Amax, logit dc)
    assert np.ptp(bend) / np.median(bend) > 0.1


@pytest.mark.slow
def test_laplace_across_the_ridge_matches_brute_force_quadrature(no_area):
    """At five grid values, the integral of the log density over dc (49 points over +-6
    conditional sds, the trapezoid rule: values only) matches the Laplace step's
    exp(lp) sqrt(2 pi / H) within 2 % (measured 0.04 %)."""
    import jax.numpy as jnp

    from identification.fitting.problem import STARTS, batched

    model, res = no_area
    lanes = [0, 2, 4, 6, 8]
    offsets = np.linspace(-6, 6, 49)
    sd = np.exp(-0.5 * res.log_det[lanes])  # the conditional sd of z_dc
    z = np.repeat(res.z[lanes], len(offsets), axis=0)
    z[:, 1] += np.outer(sd, offsets).reshape(-1)
    r, (_, ok) = batched(STARTS).residuals(
        model.problem, jnp.asarray(z), jnp.tile(model.setup.y0, (len(z), 1)),
        model.setup.observations, model.smoothing,
    )  # fmt: skip
    assert np.asarray(ok).all()
    lp = -0.5 * np.sum(np.asarray(r) ** 2, axis=1) + np.asarray(jax.vmap(model.log_prior)(z))
    lp = lp.reshape(len(lanes), len(offsets))
    brute = np.log(np.trapezoid(np.exp(lp - res.lp[lanes][:, None]), offsets * sd[:, None]))
    laplace = 0.5 * np.log(2 * np.pi) - 0.5 * res.log_det[lanes]
    np.testing.assert_allclose(brute, laplace, atol=0.02)


def test_draws_of_an_earlier_posterior_are_read_back(tmp_path):
    """`--along` draws the NUTS draws of OUT/posterior.nc over its figure."""
    import arviz as az

    from identification.bayes.posterior import read_draws

    a = np.random.default_rng(1).normal(size=(4, 30))
    path = tmp_path / "posterior.nc"
    az.from_dict(posterior={"a": a, "b": 2 * a}).to_netcdf(str(path), engine="h5netcdf")
    got = read_draws(path, ("a", "b"))
    np.testing.assert_array_equal(got["a"], a)
    np.testing.assert_array_equal(got["b"], 2 * a)
    with pytest.raises(ValueError, match=r"posterior.nc: no draws of c \(it has a, b\)"):
        read_draws(path, ("a", "c"))
    bad = tmp_path / "bad.nc"
    bad.write_text("not netcdf")
    with pytest.raises(ValueError, match="bad.nc: cannot read it as a posterior"):
        read_draws(bad, ("a",))
