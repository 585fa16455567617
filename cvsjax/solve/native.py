"""Native (numba) Rodas4 of the smooth valve law: the integrator behind `cvsjax.NativeRodas4`,
and the native baseline of benchmarks/bench_native.py.

Why: an XLA step of the 12-state model costs 20-30 us, of which the six vector-field
evaluations alone take ~7 us and the adaptive loop ~5 us (benchmarks/RESULTS.md "profile");
the whole native step, with an analytic Jacobian and an LU, takes 4-7 us. No XLA rewrite of
the step can close that (docs/numerics.md section 2.7), so the forward solve of a beat runs
here, behind `jax.pure_callback`, and the JAX model stays the source of truth:
tests/test_native.py checks this right-hand side against cvsjax's on every configuration
(1e-11), and the native beat and steady state against the JAX ones.

It is written from cvsjax's equations (cvsjax/model/: equations.py, heart.py, valves/,
smoothing.py, layout.py; the smooth surrogates are cvsjax's, not MODEL.md's) and does not
call them: parameters are the flat dict of `Parameters.to_dict()` (`Model`) or, traced,
packed by `_packed`; the smoothing widths are `cvsjax.Smoothing`'s fields. Its tables come
from the model's modules: the states and their order from `cvsjax.model.layout`, a valve
row's parameters from its law's `parameter_rows`, the unit factors from
`cvsjax.model.valves`, the septum's and the exponents' limits from `cvsjax.model.heart`,
the widths' defaults from `cvsjax.Smoothing`. Every configuration of cvsjax is covered:
each valve's law (one native piece per law: `_smith`, `_aperture`, `_mynard`, chosen by
`ValveLaw.native_code`), each chamber group (`_active_atria` by `ChamberGroup.native_code`;
the topology, each flow's chambers, from the layout's connections), the mitral's rl_form
scaled or poiseuille, aperture_stop none or amax.

The integrator is cvsjax/solve/rosenbrock.py's Rodas4 (its tableau, error norm, step-size
controller, first step, continuous extension and count of accepted and rejected steps),
with an analytic Jacobian and an LU factorisation with partial pivoting instead of forward
mode and a Gauss-Jordan inverse. The steady state for the benchmark is brute force beat by
beat, or the same type-II Anderson acceleration as `cvsjax.solve.steady.anderson_loop` (a Python
loop over native beats: one Python call per beat, none per step).

`beat_cvode` integrates the same vector field with SUNDIALS CVODE (BDF, scikit-sundae), a
second native baseline for the benchmarks. Requires numba (the `native` extra of
pyproject.toml; scikit-sundae for `beat_cvode`: the `bench` extra).
Units: mmHg, ml, ml/s, s, cm^2.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os

import jax
import jax.numpy as jnp
import numba
import numpy as np

from ..model.chambers import CHAMBER_GROUP_TYPES, ActiveAtria, chambers_of
from ..model.heart import MAX_EXPONENT, SEPTUM_MAX_ITER, SEPTUM_TOL, WALL_FIELDS
from ..model.heart import WALLS as HEART_WALLS
from ..model.layout import LOOP_CHAMBERS, LOOP_STATES, Layout, layout_of
from ..model.options import VALVE_OPTIONS, VALVES
from ..model.parameters import FIELDS
from ..model.smoothing import Smoothing
from ..model.valves import (
    CM2_TO_M2,
    PA_PER_MMHG,
    SI_PER_MMHG_S_PER_ML,
    VALVE_MODEL_TYPES,
    ApertureValve,
    MynardValve,
    SmithValve,
)  # fmt: skip
from ..model.valves.mynard import DYN_PER_CM2_PER_MMHG
from . import rosenbrock

WALLS = tuple(HEART_WALLS)
LAW_FIELDS = 8
"""A valve's packed row: R, L, then its law's parameters (`parameter_rows` order), padded."""
_OWNED = {
    *(f"{f}_{w}" for f in WALL_FIELDS for w in WALLS),
    *(f"{x}_{v}" for x in ("R", "L") for v in VALVES),
    *(n for law in VALVE_MODEL_TYPES.values() for v in VALVES for n in law.parameter_rows(v)),
    *(n for g in CHAMBER_GROUP_TYPES.values() for n in g.parameter_rows()),
}
LOOP_SCALARS = tuple(n for n in FIELDS if n not in _OWNED)
"""The parameters of neither a wall, a valve nor a chamber group, in `FIELDS` order."""
GROUP_SCALARS = tuple(n for g in CHAMBER_GROUP_TYPES.values() for n in g.parameter_rows())
"""Every chamber group's parameters (`ChamberGroup.parameter_rows`)."""
SMOOTHING_SCALARS = ("w_pressure", "w_flow", "w_area", "offset", "relax")
SCALARS = LOOP_SCALARS + GROUP_SCALARS + SMOOTHING_SCALARS
"""The packed scalars: the loop's parameters, the chamber groups', the smoothing widths."""
N_SCALARS = len(SCALARS)
_S = {n: i for i, n in enumerate(SCALARS)}
(V0_PCD, LAMBDA_PCD, P0_PCD, E_AO, E_VC, E_PA, E_PU, R_SYS, R_PUL, HR, P_TH, B, C, V_TOTAL,
 EPS, MU, RHO, L_MT) = (_S[n] for n in (
    "V0_pcd", "lambda_pcd", "P0_pcd", "E_ao", "E_vc", "E_pa", "E_pu", "R_sys", "R_pul", "HR",
    "P_th", "B", "C", "V_total", "eps", "mu", "rho", "l_mt"))  # fmt: skip
(E_ACT_LA, E_PASS_LA, V0_LA, E_ACT_RA, E_PASS_RA, V0_RA, B_A, AV_DELAY) = (
    _S[n] for n in ("E_act_la", "E_pass_la", "V0_la", "E_act_ra", "E_pass_ra", "V0_ra", "B_a",
                    "AV_delay"))  # fmt: skip
W_PRESSURE, W_FLOW, W_AREA, OFFSET, RELAX = (_S[n] for n in SMOOTHING_SCALARS)
EES, VD, V0, LAM, P0 = (WALL_FIELDS.index(f) for f in ("Ees", "Vd", "V0", "lambda", "P0"))
VR, VL = 0, 1  # a valve's row: R, L, then its law's parameters


def _law_fields(law) -> tuple[str, ...]:
    """A law's parameters (its `parameter_rows` on a suffixed valve, the suffix dropped), in
    their packed order."""
    return tuple(n.removesuffix("_tc") for n in law.parameter_rows("tc"))


def _slots(law, *fields) -> tuple[int, ...]:
    """The packed row's slots of a law's `fields`."""
    return tuple(2 + _law_fields(law).index(f) for f in fields)


VKS, VOMEGA, VD_, VAMAX, VDC = _slots(ApertureValve, "Ks", "omega", "D", "Amax", "dc")
MK_VO, MK_VC, MDP_OPEN, MDP_CLOSE, MM_ST, MM_RG, MA_ANN, ML_EFF = _slots(
    MynardValve, "K_vo", "K_vc", "dP_open", "dP_close", "M_st", "M_rg", "A_ann", "l_eff"
)
SMITH, APERTURE, MYNARD = (law.native_code for law in (SmithValve, ApertureValve, MynardValve))
"""The native pieces, by `ValveLaw.native_code`."""
ACTIVE_ATRIA = ActiveAtria.native_code
"""The native piece of a chamber group, by `ChamberGroup.native_code` (0: none)."""
CHAMBER_ROWS = LOOP_CHAMBERS + tuple(c for g in CHAMBER_GROUP_TYPES.values() for c in g.chambers)
"""The rows of the pressure arrays: the loop's chambers, then every group's."""
PU, LV, AO, VC, RV, PA = (CHAMBER_ROWS.index(c) for c in LOOP_CHAMBERS)
LA, RA = (CHAMBER_ROWS.index(c) for c in ActiveAtria.chambers)
N_CHAMBERS = len(CHAMBER_ROWS)
MAX_FLOWS = 16
"""Flow slots: the four valves, then the layout's resistances."""
I_PU, I_LV, I_AO, I_VC, I_RV, I_PA = (LOOP_STATES.index(f"V_{c}") for c in LOOP_CHAMBERS)
"""The state indices of the loop's volumes (the same in every configuration)."""
# configuration codes (cfg array): the chamber group's native code, poiseuille mitral, stop
# at Amax, n, per valve its law's native code and the state indices of its own states (A_v,
# dA_v; zeta_v), the periodic driver, and the topology: the number of flows, each flow's up
# and down chamber rows, each resistance's scalar index, each chamber row's volume state
GROUP, POISEUILLE, STOP, NSTATE, MODEL0, IA0, IDA0, PERIODIC, NFLOW = 0, 1, 2, 3, 4, 8, 12, 16, 17
FLOW_UP0 = 18
FLOW_DOWN0 = FLOW_UP0 + MAX_FLOWS
RES_R0 = FLOW_DOWN0 + MAX_FLOWS
VOL0 = RES_R0 + MAX_FLOWS
N_CODES = VOL0 + N_CHAMBERS
Q_STATE = np.array([LOOP_STATES.index(f"Q_{v}") for v in VALVES])
SMOOTHING = {f.name: f.default for f in dataclasses.fields(Smoothing)}
"""cvsjax.Smoothing()'s defaults: widths [mmHg, ml/s, cm^2], offset [widths], relax [s]."""


# ---- configuration and parameters -----------------------------------------------------


def _model(params: dict, option: str) -> int:
    """The native code of the law an option names (`ValveLaw.native_code`; default Smith's)."""
    law = VALVE_MODEL_TYPES.get(params.get(option, SmithValve.name), SmithValve)
    if law.native_code is None:
        raise ValueError(
            f"{option} = {law.name!r}: the native kernel (NativeRodas4, integrator native) "
            "does not cover this valve law; use cvsjax.Rodas4(...) (integrator rodas4)"
        )
    return law.native_code


def _law_name(options: dict, valve: str) -> str:
    return VALVE_MODEL_TYPES.get(options.get(VALVE_OPTIONS[valve]), SmithValve).name


def state_names(params: dict) -> tuple[str, ...]:
    """The states in cvsjax's order (`cvsjax.model.layout.Layout.names`) of the options in
    `params` (a flat dict)."""
    laws = tuple(_law_name(params, v) for v in VALVES)
    for v in VALVES:
        _model(params, VALVE_OPTIONS[v])  # refuse a law without a native piece
    return Layout(chambers_of(params).name, laws).names


def _scalar(key, params, smoothing):
    """A packed scalar: a parameter, or a smoothing width (w_pressure -> pressure, ...)."""
    if key in SMOOTHING_SCALARS:
        return smoothing[key.removeprefix("w_")]
    return params[key]


def _packed(params, smoothing, stack, options):
    """(scalars, walls (3, 5), valves (4, 2 + `LAW_FIELDS`)) from name -> value lookups, by
    `stack`; a valve's row is R, L and its law's parameters (`options` say which law)."""
    scalars = stack([_scalar(k, params, smoothing) for k in SCALARS])
    walls = stack([stack([params[f"{f}_{w}"] for f in WALL_FIELDS]) for w in WALLS])
    rows = []
    for v in VALVES:
        own = [params[n] for n in VALVE_MODEL_TYPES[_law_name(options, v)].parameter_rows(v)]
        zero = 0.0 * params[f"R_{v}"]
        rows.append(stack([params[f"R_{v}"], params[f"L_{v}"], *own]
                          + [zero] * (LAW_FIELDS - len(own))))  # fmt: skip
    return scalars, walls, stack(rows)


def configuration(options: dict, names: tuple[str, ...]) -> np.ndarray:
    """The int64 codes `cfg` of a configuration: its options, state names and topology (the
    layout's connections)."""
    group = chambers_of(options)
    lay = Layout(group.name, tuple(_law_name(options, v) for v in VALVES))
    cfg = np.zeros(N_CODES, np.int64)
    cfg[GROUP] = group.native_code
    cfg[PERIODIC] = group.periodic_driver
    cfg[POISEUILLE] = options.get("rl_form", "scaled") == "poiseuille"
    cfg[STOP] = options.get("aperture_stop", "none") == "amax"
    cfg[NSTATE] = len(names)
    for k, v in enumerate(VALVES):
        cfg[MODEL0 + k] = _model(options, VALVE_OPTIONS[v])
        own = VALVE_MODEL_TYPES[_law_name(options, v)].extra_states(v)
        for slot, name in zip((IA0, IDA0), own):
            cfg[slot + k] = names.index(name)
    ends = [lay.valve_connection[v] for v in VALVES] + list(lay.resistances)
    cfg[NFLOW] = len(ends)
    for j, c in enumerate(ends):
        cfg[FLOW_UP0 + j] = CHAMBER_ROWS.index(c.up)
        cfg[FLOW_DOWN0 + j] = CHAMBER_ROWS.index(c.down)
    for j, r in enumerate(lay.resistances):
        cfg[RES_R0 + j] = _S[r.resistance]
    cfg[VOL0 : VOL0 + N_CHAMBERS] = -1
    for c in lay.chambers:
        cfg[VOL0 + CHAMBER_ROWS.index(c)] = names.index(f"V_{c}")
    return cfg


class Model:
    """Packed parameters of one configuration for the compiled functions.

    `params`: flat name -> value (and the options), `smoothing`: `SMOOTHING`'s keys.
    Fields: `scalars`, `walls` (3, 5), `valves` (4, 7), `cfg` (int64 codes), `names`, `n`.
    """

    def __init__(self, params: dict, smoothing: dict | None = None):
        sm = {k: float(v) for k, v in {**SMOOTHING, **(smoothing or {})}.items()}
        values = {k: float(v) for k, v in params.items() if not isinstance(v, str)}
        self.scalars, self.walls, self.valves = _packed(values, sm, np.array, params)
        self.names = state_names(params)
        self.n = len(self.names)
        self.cfg = configuration(params, self.names)
        self.period = 60.0 / values["HR"]
        self.v_total = values["V_total"]
        self.volume_idx = np.array([i for i, n in enumerate(self.names) if n.startswith("V_")])
        self.scale = np.array([1.0 if n[0] in "VQ" else 0.01 for n in self.names])
        self.args = (self.scalars, self.walls, self.valves, self.cfg)


# ---- the vector field -----------------------------------------------------------------

_jit = numba.njit(cache=True, fastmath=False, error_model="numpy", nogil=True)


@_jit
def _step(x, w):
    """Smooth Heaviside 0.5 (1 + tanh(x / w)) and its derivative in x."""
    th = math.tanh(x / w)
    return 0.5 * (1.0 + th), 0.5 * (1.0 + th) * (1.0 - th) / w


@_jit
def _positive_part(x, w):
    """w softplus(x / w) (as jax.nn.softplus: max(u, 0) + log1p(exp(-|u|))), its derivative."""
    u = x / w
    sp = max(u, 0.0) + math.log1p(math.exp(-abs(u)))
    if u >= 0.0:
        sig = 1.0 / (1.0 + math.exp(-u))
    else:
        eu = math.exp(u)
        sig = eu / (1.0 + eu)
    return w * sp, sig


@_jit
def _wall(v, e, wp):
    """Wall pressure [mmHg], its dP/dV with the exponent's cap, dP/de, and the Newton slope
    (cvsjax.model.heart.wall_stiffness: no cap indicator)."""
    u = wp[LAM] * (v - wp[V0])
    capped = u < MAX_EXPONENT
    em1 = math.expm1(u if capped else MAX_EXPONENT)
    ex = em1 + 1.0
    p = e * wp[EES] * (v - wp[VD]) + (1.0 - e) * wp[P0] * em1
    slope = e * wp[EES] + (1.0 - e) * wp[P0] * wp[LAM] * ex
    dpdv = e * wp[EES] + ((1.0 - e) * wp[P0] * wp[LAM] * ex if capped else 0.0)
    dpde = wp[EES] * (v - wp[VD]) - wp[P0] * em1
    return p, dpdv, dpde, slope


@_jit
def _septum(v_lv, v_rv, e, walls):
    """V_spt [ml] as cvsjax.model.heart.septum_volume: Newton from V0_spt (steps clipped to 10 ml)
    to a step below 1e-13 relative, NaN if not converged to 1e-6, then one more step."""
    lvf, rvf, spt = walls[0], walls[1], walls[2]
    s = spt[V0]
    ds = math.inf
    i = 0
    while abs(ds) > SEPTUM_TOL * (1.0 + abs(s)) and i < SEPTUM_MAX_ITER:
        a = _wall(s, e, spt)
        b = _wall(v_lv - s, e, lvf)
        c = _wall(v_rv + s, e, rvf)
        ds = (a[0] - b[0] + c[0]) / (a[3] + b[3] + c[3])
        ds = min(max(ds, -10.0), 10.0)
        s = s - ds
        i += 1
    if not abs(ds) <= 1e-6 * (1.0 + abs(s)):
        s = math.nan
    a = _wall(s, e, spt)
    b = _wall(v_lv - s, e, lvf)
    c = _wall(v_rv + s, e, rvf)
    return s - (a[0] - b[0] + c[0]) / (a[3] + b[3] + c[3])


@_jit
def _wrapped(tau, centre, period):
    return (tau - centre + 0.5 * period) % period - 0.5 * period


@_jit
def _active_atria(tau, y, sc, cfg, P, G, jac):
    """Section 11.2's atria (cvsjax.model.chambers.ActiveAtria.signals): P_la, P_ra into P
    and, if `jac`, their gradients into G."""
    period = 60.0 / sc[HR]
    da = _wrapped(tau, sc[C] - sc[AV_DELAY], period)
    ea = math.exp(-sc[B_A] * da * da)
    dea = -2.0 * sc[B_A] * da * ea
    il, ir = cfg[VOL0 + LA], cfg[VOL0 + RA]
    P[LA] = (sc[E_PASS_LA] + sc[E_ACT_LA] * ea) * (y[il] - sc[V0_LA]) + sc[P_TH]
    P[RA] = (sc[E_PASS_RA] + sc[E_ACT_RA] * ea) * (y[ir] - sc[V0_RA]) + sc[P_TH]
    if jac:
        G[LA, 0] = sc[E_ACT_LA] * dea * (y[il] - sc[V0_LA])
        G[LA, 1 + il] = sc[E_PASS_LA] + sc[E_ACT_LA] * ea
        G[RA, 0] = sc[E_ACT_RA] * dea * (y[ir] - sc[V0_RA])
        G[RA, 1 + ir] = sc[E_PASS_RA] + sc[E_ACT_RA] * ea


@_jit
def _pressures(tau, y, sc, walls, cfg, P, G, jac):
    """Chamber pressures P[`N_CHAMBERS`] [mmHg] and, if `jac`, their gradients
    G[`N_CHAMBERS`, 1 + n] (column 0 d/dtau, column 1 + i d/dy_i): the loop's, then the
    chamber group's piece (by `ChamberGroup.native_code`)."""
    period = 60.0 / sc[HR]
    if cfg[PERIODIC] == 1:
        d = _wrapped(tau, sc[C], period)
    else:
        d = tau - sc[C]
    e = math.exp(-sc[B] * d * d)
    de = -2.0 * sc[B] * d * e
    v_lv, v_rv = y[I_LV], y[I_RV]
    s = _septum(v_lv, v_rv, e, walls)
    a = _wall(s, e, walls[2])
    lf = _wall(v_lv - s, e, walls[0])
    rf = _wall(v_rv + s, e, walls[1])
    u = sc[LAMBDA_PCD] * (v_lv + v_rv - sc[V0_PCD])
    capped = u < MAX_EXPONENT
    uc = u if capped else MAX_EXPONENT
    p_peri = sc[P0_PCD] * math.expm1(uc) + sc[P_TH]
    P[LV] = lf[0] + p_peri
    P[RV] = rf[0] + p_peri
    P[AO] = sc[E_AO] * y[I_AO]
    P[VC] = sc[E_VC] * y[I_VC]
    P[PA] = sc[E_PA] * y[I_PA] + sc[P_TH]
    P[PU] = sc[E_PU] * y[I_PU] + sc[P_TH]
    if jac:
        G[:, :] = 0.0
        # septum by the implicit function theorem: F = P_spt(s) - P_lvf(V_lv - s) + P_rvf(V_rv + s)
        k = a[3] + lf[3] + rf[3]
        ds_dlv = lf[1] / k
        ds_drv = -rf[1] / k
        ds_de = -(a[2] - lf[2] + rf[2]) / k
        kp = sc[P0_PCD] * sc[LAMBDA_PCD] * math.exp(uc) if capped else 0.0
        G[LV, 0] = (lf[2] - lf[1] * ds_de) * de
        G[LV, 1 + I_LV] = lf[1] * (1.0 - ds_dlv) + kp
        G[LV, 1 + I_RV] = -lf[1] * ds_drv + kp
        G[RV, 0] = (rf[2] + rf[1] * ds_de) * de
        G[RV, 1 + I_LV] = rf[1] * ds_dlv + kp
        G[RV, 1 + I_RV] = rf[1] * (1.0 + ds_drv) + kp
        G[AO, 1 + I_AO] = sc[E_AO]
        G[VC, 1 + I_VC] = sc[E_VC]
        G[PA, 1 + I_PA] = sc[E_PA]
        G[PU, 1 + I_PU] = sc[E_PU]
    if cfg[GROUP] == ACTIVE_ATRIA:
        _active_atria(tau, y, sc, cfg, P, G, jac)


@_jit
def _smith(k, dp, gdp, y, vp, sc, f, J, flows, fgrad, jac):
    """Smith's smooth law on valve k: dQ/dt = g (dP - R Q) / L, the chambers see
    positive_part(Q)."""
    iq = Q_STATE[k]
    q = y[iq]
    wf = sc[W_FLOW]
    sp, dsp = _step(dp, sc[W_PRESSURE])
    sq, dsq = _step(q, wf)
    gate = sp + sq - sp * sq
    r = dp - vp[VR] * q
    f[iq] = gate * r / vp[VL]
    seen, dseen = _positive_part(q, wf)
    flows[k] = seen
    if jac:
        c_dp = (dsp * (1.0 - sq) * r + gate) / vp[VL]
        for j in range(gdp.shape[0]):
            J[iq, j] = c_dp * gdp[j]
            fgrad[k, j] = 0.0
        J[iq, 1 + iq] += (dsq * (1.0 - sp) * r - gate * vp[VR]) / vp[VL]
        fgrad[k, 1 + iq] = dseen


@_jit
def _aperture(k, dp, gdp, y, vp, sc, cfg, f, J, flows, fgrad, jac):
    """Paeme's aperture on valve k, smooth (cvsjax.model.valves.ApertureValve.derivatives)."""
    iq, ia, ida = Q_STATE[k], cfg[IA0 + k], cfg[IDA0 + k]
    q, area, d_area = y[iq], y[ia], y[ida]
    wa = sc[W_AREA]
    om = vp[VOMEGA]
    w2 = om * om
    accel = w2 * (vp[VAMAX] - area) * vp[VKS] * dp * PA_PER_MMHG - 2.0 * vp[VD_] * om * d_area
    accel -= w2 * area
    acc_dp = w2 * (vp[VAMAX] - area) * vp[VKS] * PA_PER_MMHG
    acc_a = -w2 * vp[VKS] * dp * PA_PER_MMHG - w2
    acc_da = -2.0 * vp[VD_] * om
    sp, dsp = _step(dp, sc[W_PRESSURE])
    sa, dsa = _step(area - (vp[VDC] + sc[OFFSET] * wa), wa)
    gate = sp + sa - sp * sa
    g_dp, g_a = dsp * (1.0 - sa), dsa * (1.0 - sp)
    relax = sc[RELAX]
    dd = gate * accel - (1.0 - gate) * d_area / relax
    dd_dp = g_dp * accel + gate * acc_dp + g_dp * d_area / relax
    dd_a = g_a * accel + gate * acc_a + g_a * d_area / relax
    dd_da = gate * acc_da - (1.0 - gate) / relax
    if cfg[STOP] == 1:
        near, dnear = _step(area - (vp[VAMAX] - sc[OFFSET] * wa), wa)
        pp, dpp = _positive_part(d_area, 1e-2 * sc[W_FLOW])
        dd -= near * pp * pp / wa
        dd_a -= dnear * pp * pp / wa
        dd_da -= near * 2.0 * pp * dpp / wa
    da = gate * d_area
    a0 = area + sc[EPS]
    if a0 > 0.01 * sc[EPS]:
        areg, dareg = a0, 1.0
    else:
        areg, dareg = 0.01 * sc[EPS], 0.0
    if cfg[POISEUILLE] == 1 and k == 0:
        a_si = areg * CM2_TO_M2
        r = 8.0 * math.pi * sc[MU] * sc[L_MT] / (a_si * a_si) / SI_PER_MMHG_S_PER_ML
        ell = sc[RHO] * sc[L_MT] / a_si / SI_PER_MMHG_S_PER_ML
    else:
        r = vp[VR] * (vp[VAMAX] / areg) ** 2
        ell = vp[VL] * vp[VAMAX] / areg
    rest = dp - r * q
    f[iq] = rest / ell + q * da / areg
    f[ia] = da
    f[ida] = dd
    flows[k] = q
    if jac:
        dr_a = -2.0 * r / areg * dareg
        dell_a = -ell / areg * dareg
        c_q, c_a, c_da = 1.0 / ell + q / areg * g_dp * d_area, g_dp * d_area, dd_dp
        for j in range(gdp.shape[0]):
            J[iq, j] = c_q * gdp[j]
            J[ia, j] = c_a * gdp[j]
            J[ida, j] = c_da * gdp[j]
            fgrad[k, j] = 0.0
        J[iq, 1 + iq] += -r / ell + da / areg
        J[iq, 1 + ia] += (-dr_a * q / ell - rest * dell_a / (ell * ell)
                          + q * (g_a * d_area / areg - da * dareg / (areg * areg)))  # fmt: skip
        J[iq, 1 + ida] += q / areg * gate
        J[ia, 1 + ia] += g_a * d_area
        J[ia, 1 + ida] += gate
        J[ida, 1 + ia] += dd_a
        J[ida, 1 + ida] += dd_da
        fgrad[k, 1 + iq] = 1.0


@_jit
def _mynard(k, dp, gdp, y, vp, sc, cfg, f, J, flows, fgrad, jac):
    """Mynard's law on valve k, smooth (cvsjax.model.valves.MynardValve.derivatives)."""
    iq, iz = Q_STATE[k], cfg[IA0 + k]
    q, zeta = y[iq], y[iz]
    wp = sc[W_PRESSURE]
    opening, d_open = _positive_part(dp - vp[MDP_OPEN], wp)
    closing, d_close = _positive_part(vp[MDP_CLOSE] - dp, wp)
    closing = -closing
    f[iz] = (1.0 - zeta) * vp[MK_VO] * opening + zeta * vp[MK_VC] * closing
    span = (vp[MM_ST] - vp[MM_RG]) * vp[MA_ANN]
    a0 = vp[MM_RG] * vp[MA_ANN] + span * zeta + sc[EPS]
    if a0 > 0.01 * sc[EPS]:
        areg, dareg = a0, span
    else:
        areg, dareg = 0.01 * sc[EPS], 0.0
    rho = 1e-3 * sc[RHO]
    b = rho / (2.0 * areg * areg) / DYN_PER_CM2_PER_MMHG
    ell = rho * vp[ML_EFF] / areg / DYN_PER_CM2_PER_MMHG
    rest = dp - b * q * abs(q)
    f[iq] = rest / ell
    flows[k] = q
    if jac:
        cz = (1.0 - zeta) * vp[MK_VO] * d_open + zeta * vp[MK_VC] * d_close
        for j in range(gdp.shape[0]):
            J[iq, j] = gdp[j] / ell
            J[iz, j] = cz * gdp[j]
            fgrad[k, j] = 0.0
        J[iq, 1 + iq] += -2.0 * b * abs(q) / ell
        db = -2.0 * b / areg * dareg
        dell = -ell / areg * dareg
        J[iq, 1 + iz] += -db * q * abs(q) / ell - rest * dell / (ell * ell)
        J[iz, 1 + iz] += -vp[MK_VO] * opening + vp[MK_VC] * closing
        fgrad[k, 1 + iq] = 1.0


@_jit
def _field(tau, y, sc, walls, valves, cfg, f, J, P, G, flows, fgrad, gdp, jac):
    """dy/dt into f (n,) and, if `jac`, [df/dtau, df/dy] into J (n, 1 + n)."""
    _pressures(tau, y, sc, walls, cfg, P, G, jac)
    if jac:
        J[:, :] = 0.0
    m = J.shape[1]
    for k in range(4):
        up, down = cfg[FLOW_UP0 + k], cfg[FLOW_DOWN0 + k]
        dp = P[up] - P[down]
        if jac:
            for j in range(m):
                gdp[j] = G[up, j] - G[down, j]
        if cfg[MODEL0 + k] == APERTURE:
            _aperture(k, dp, gdp, y, valves[k], sc, cfg, f, J, flows, fgrad, jac)
        elif cfg[MODEL0 + k] == MYNARD:
            _mynard(k, dp, gdp, y, valves[k], sc, cfg, f, J, flows, fgrad, jac)
        else:
            _smith(k, dp, gdp, y, valves[k], sc, f, J, flows, fgrad, jac)
    # resistances: the flows after the valves'
    n_flow = cfg[NFLOW]
    for j in range(4, n_flow):
        up, down, r = cfg[FLOW_UP0 + j], cfg[FLOW_DOWN0 + j], sc[cfg[RES_R0 + j - 4]]
        flows[j] = (P[up] - P[down]) / r
        if jac:
            for i in range(m):
                fgrad[j, i] = (G[up, i] - G[down, i]) / r
    # volumes: inflow - outflow over the layout's connections
    for c in range(N_CHAMBERS):
        if cfg[VOL0 + c] >= 0:
            f[cfg[VOL0 + c]] = 0.0
    for j in range(n_flow):
        iu, idn = cfg[VOL0 + cfg[FLOW_UP0 + j]], cfg[VOL0 + cfg[FLOW_DOWN0 + j]]
        f[iu] -= flows[j]
        f[idn] += flows[j]
        if jac:
            for i in range(m):
                J[iu, i] -= fgrad[j, i]
                J[idn, i] += fgrad[j, i]


@_jit
def _workspace(n):
    """Scratch arrays of `_field`: P, G, flows, their gradients, a gradient row."""
    return (np.zeros(N_CHAMBERS), np.zeros((N_CHAMBERS, n + 1)), np.zeros(MAX_FLOWS),
            np.zeros((MAX_FLOWS, n + 1)), np.zeros(n + 1))  # fmt: skip


@_jit
def _rhs(tau, y, sc, walls, valves, cfg):
    n = y.shape[0]
    f = np.zeros(n)
    J = np.zeros((n, n + 1))
    _field(tau, y, sc, walls, valves, cfg, f, J, *_workspace(n), True)
    return f, J


def rhs(model: Model, tau: float, y) -> np.ndarray:
    """dy/dt at beat time `tau` [s] and state `y` (cvsjax's smooth `vector_field`)."""
    return _rhs(float(tau), np.asarray(y, np.float64), *model.args)[0]


def jacobian(model: Model, tau: float, y) -> np.ndarray:
    """[df/dtau, df/dy] (n, 1 + n), analytic."""
    return _rhs(float(tau), np.asarray(y, np.float64), *model.args)[1]


# ---- Rodas4 -------------------------------------------------------------------------


def _lower(rows, width=5):
    """A tableau's lower-triangular rows (tuples) as a (len(rows), width) array."""
    out = np.zeros((len(rows), width))
    for i, row in enumerate(rows):
        out[i, : len(row)] = row
    return out


GAMMA = rosenbrock.GAMMA
C_ = np.array(rosenbrock.C)
D_ = np.array(rosenbrock.D)
A_ = _lower(rosenbrock.A)
CC_ = _lower(rosenbrock.CC)
DENSE_ = np.array(rosenbrock.DENSE)
SAFETY, GROW, SHRINK = rosenbrock.SAFETY, rosenbrock.GROW, rosenbrock.SHRINK


@_jit
def _lu(a, piv):
    """In-place LU with partial pivoting of a (n, n); False if singular."""
    n = a.shape[0]
    for k in range(n):
        p = k
        big = abs(a[k, k])
        for i in range(k + 1, n):
            if abs(a[i, k]) > big:
                big, p = abs(a[i, k]), i
        piv[k] = p
        if big == 0.0 or not math.isfinite(big):
            return False
        if p != k:
            for j in range(n):
                a[k, j], a[p, j] = a[p, j], a[k, j]
        inv = 1.0 / a[k, k]
        for i in range(k + 1, n):
            m = a[i, k] * inv
            a[i, k] = m
            if m != 0.0:
                for j in range(k + 1, n):
                    a[i, j] -= m * a[k, j]
    return True


@_jit
def _lu_solve(a, piv, b):
    """Solve in place for b with the factors of `_lu`."""
    n = a.shape[0]
    for k in range(n):
        p = piv[k]
        if p != k:
            b[k], b[p] = b[p], b[k]
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= a[i, j] * b[j]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= a[i, j] * b[j]
        b[i] = s / a[i, i]


@_jit
def _rodas4(y0, t0, t1, rtol, atol, max_steps, sc, walls, valves, cfg, ts, order, ys, tan):
    """cvsjax.solve.rosenbrock.solve: (y(t1), attempted steps, reached t1); the states at the
    save times `ts` (m,) into `ys` (m, n) from the continuous extension (`order`: the
    argsort of ts; a time never reached keeps its row).

    `tan` (`_no_tangents` for none): the forward tangents of p directions, (S (p, n): dy0
    in, dy(t1) out; dsc (p, scalars), dwalls (p, 3, 5), dvalves (p, 4, 2 + LAW_FIELDS): the
    packed parameters' tangents; rates (m, n) out: d ys / d ts, the continuous extension's
    rate (f(t0, y0) at a time <= t0); dys (p, m, n) out), the exact derivative of the
    discrete steps (`_tangent_step`) with the step sizes held, as the XLA Rodas4's; the end
    time's T = 60 / HR moves y(t1) by f(t1, y) dT."""
    n = y0.shape[0]
    m = ts.shape[0]
    S, dsc, dwalls, dvalves, rates, dys = tan
    p = S.shape[0]
    tangents = rates.shape[0] > 0
    nxt = 0
    while nxt < m and ts[order[nxt]] <= t0:
        ys[order[nxt]] = y0
        for d in range(p):
            dys[d, order[nxt]] = S[d]
        if tangents:
            P0, G0, fl0, fg0, gd0 = _workspace(n)
            _field(t0, y0, sc, walls, valves, cfg, rates[order[nxt]], np.zeros((0, 0)), P0, G0,
                   fl0, fg0, gd0, False)  # fmt: skip
        nxt += 1
    f0 = np.zeros(n)
    fi = np.zeros(n)
    J = np.zeros((n, n + 1))
    W = np.zeros((n, n))
    piv = np.zeros(n, np.int64)
    ks = np.zeros((6, n))
    fs = np.zeros((6, n))  # the stages' f, the unperturbed side of `_tangent_step`'s differences
    yi = np.zeros(n)
    y_new = np.zeros(n)
    P, G, flows, fgrad, gdp = _workspace(n)
    S_new, dks = np.zeros((p, n)), np.zeros((p, 6, n))
    work = _tangent_workspace(n, sc, walls, valves)
    y = y0.copy()
    span = t1 - t0
    h = 1e-4 * span
    h_min = 1e-14 * span
    t = t0
    h_old, err_old, rejected = 0.0, 1.0, False
    steps = 0
    while t < t1 and steps < max_steps and h > h_min:
        h = min(h, t1 - t)
        _field(t, y, sc, walls, valves, cfg, f0, J, P, G, flows, fgrad, gdp, True)
        for i in range(n):
            for j in range(n):
                W[i, j] = -J[i, 1 + j]
            W[i, i] += 1.0 / (GAMMA * h)
        ok = _lu(W, piv)
        err = math.inf
        if ok:
            for s in range(6):
                if s == 0:
                    fi[:] = f0
                else:
                    for i in range(n):
                        acc = y[i]
                        for j in range(s):
                            acc += A_[s, j] * ks[j, i]
                        yi[i] = acc
                    _field(t + C_[s] * h, yi, sc, walls, valves, cfg, fi, J, P, G, flows,
                           fgrad, gdp, False)  # fmt: skip
                fs[s] = fi
                for i in range(n):
                    acc = 0.0
                    for j in range(s):
                        acc += CC_[s, j] * ks[j, i]
                    ks[s, i] = fi[i] + h * D_[s] * J[i, 0] + acc / h
                _lu_solve(W, piv, ks[s])
            acc2 = 0.0
            for i in range(n):
                v = y[i]
                for j in range(5):
                    v += A_[5, j] * ks[j, i]
                y_new[i] = v + ks[5, i]
                sc_i = atol + rtol * max(abs(y[i]), abs(y_new[i]))
                acc2 += (ks[5, i] / sc_i) ** 2
            err = math.sqrt(acc2 / n)
            if not math.isfinite(err):
                err = math.inf
        accept = err <= 1.0
        fac = min(max(err**0.25 / SAFETY, SHRINK), GROW)
        if accept and h_old > 0.0:
            predicted = (h_old / h) * (err**2 / err_old) ** 0.25 / SAFETY
            fac = max(fac, min(max(predicted, SHRINK), GROW))
        h_next = min(h / fac, h) if (accept and rejected) else h / fac
        if accept:
            t_end = t1 if t1 - (t + h) < 1e-12 * span else t + h
            if p > 0:
                _tangent_shared(t, h, y, ks, J, sc, walls, valves, cfg, work)
            for d in range(p):
                _tangent_step(t, h, y, ks, fs, W, piv, S[d], dsc[d], dwalls[d], dvalves[d], sc,
                              walls, valves, cfg, dks[d], S_new[d], work)  # fmt: skip
            while nxt < m and ts[order[nxt]] <= t_end:
                s_at = (ts[order[nxt]] - t) / h
                _dense_into(ys[order[nxt]], y, y_new, ks, s_at)
                for d in range(p):
                    _dense_into(dys[d, order[nxt]], S[d], S_new[d], dks[d], s_at)
                if tangents:
                    rates[order[nxt]] = 0.0
                    _dense_rate_add(rates[order[nxt]], y, y_new, ks, s_at, 1.0 / h)
                nxt += 1
            t = t_end
            y[:] = y_new
            S[:] = S_new
            h_old = h
            err_old = max(err, 1e-2)
        rejected = not accept
        h = h_next
        steps += 1
    if p > 0 and t >= t1:  # the end time T = 60 / HR: dy(t1) += f(t1, y) dT
        _field(t1, y, sc, walls, valves, cfg, fi, J, P, G, flows, fgrad, gdp, False)
        for d in range(p):
            d_end = -60.0 * dsc[d, HR] / (sc[HR] * sc[HR])
            for i in range(n):
                S[d, i] += fi[i] * d_end
    return y, steps, t >= t1


@_jit
def _dense_terms(ks, i):
    """The continuous extension's two stage combinations (`rosenbrock.DENSE`) of state i."""
    d0 = 0.0
    d1 = 0.0
    for j in range(5):
        d0 += DENSE_[0, j] * ks[j, i]
        d1 += DENSE_[1, j] * ks[j, i]
    return d0, d1


@_jit
def _dense_into(out, y0, y1, ks, s):
    """The continuous extension at s in [0, 1] (`rosenbrock.dense_value`) into `out`."""
    s = min(max(s, 0.0), 1.0)
    s1 = 1.0 - s
    for i in range(y0.shape[0]):
        d0, d1 = _dense_terms(ks, i)
        out[i] = y0[i] * s1 + s * (y1[i] + s1 * (d0 + s * d1))


@_jit
def _dense_rate_add(out, y0, y1, ks, s, scale):
    """out += scale d/ds of the continuous extension at s in [0, 1] (`_dense_into`)."""
    s = min(max(s, 0.0), 1.0)
    s1 = 1.0 - s
    for i in range(y0.shape[0]):
        d0, d1 = _dense_terms(ks, i)
        q = d0 + s * d1
        out[i] += scale * (-y0[i] + y1[i] + s1 * q + s * (s1 * d1 - q))


FD_STEP = 1e-6
"""The relative size of the one-sided differences of df/dy along a stage (`_tangent_shared`):
the largest component moves by 1e-6 of its magnitude (+ 1e-3)."""
PARAMETER_STEP = 1e-8
"""The same for the one-sided differences along a parameter direction (`_tangent_step`): about
the square root of float64's epsilon, where truncation and round-off balance. Against the XLA
Rodas4's exact tangents (RESULTS "native_derivatives", rtol 1e-6): 4.0e-5 of a column's
scale at worst on imi (dc, whose smoothed aperture law bends sharply: truncation; 4e-6 at
1e-9) and 3.3e-5 on healthy_atria (2.9e-4 at 1e-9: round-off on a weak parameter)."""


@_jit
def _fd_eps(y, dy, sc, dsc, walls, dwalls, valves, dvalves, step):
    """The difference step along (dy, dsc, dwalls, dvalves) whose largest component moves by
    `step` of its magnitude (+ 1e-3); 0 for a zero direction."""
    r = 0.0
    for i in range(y.shape[0]):
        r = max(r, abs(dy[i]) / (abs(y[i]) + 1e-3))
    for i in range(sc.shape[0]):
        r = max(r, abs(dsc[i]) / (abs(sc[i]) + 1e-3))
    for i in range(walls.shape[0]):
        for j in range(walls.shape[1]):
            r = max(r, abs(dwalls[i, j]) / (abs(walls[i, j]) + 1e-3))
    for i in range(valves.shape[0]):
        for j in range(valves.shape[1]):
            r = max(r, abs(dvalves[i, j]) / (abs(valves[i, j]) + 1e-3))
    return step / r if r > 0.0 else 0.0


@_jit
def _tangent_workspace(n, sc, walls, valves):
    """Scratch arrays of `_tangent_shared`, `_tangent_step` and `_field_along`: f and J
    pairs, a state, a stage tangent, perturbed packed parameters, `_workspace`'s; the
    stages' Jacobians Js (6, n, n + 1), their second derivatives along the stages Ks (6, n,
    n) and along time Kt (n, n); the parameter direction's dJ (n, n + 1)."""
    P, G, flows, fgrad, gdp = _workspace(n)
    return (np.zeros(n), np.zeros(n), np.zeros((n, n + 1)), np.zeros((n, n + 1)),
            np.zeros(n), np.zeros(n), np.zeros_like(sc), np.zeros_like(walls),
            np.zeros_like(valves), P, G, flows, fgrad, gdp, np.zeros((6, n, n + 1)),
            np.zeros((6, n, n)), np.zeros((n, n)), np.zeros((n, n + 1)), np.zeros(n),
            np.zeros_like(sc), np.zeros_like(walls), np.zeros_like(valves),
            np.zeros(n))  # fmt: skip


@_jit
def _field_along(t, y, dy, eps, sc, dsc, walls, dwalls, valves, dvalves, cfg, f, J, work, jac):
    """f (and, if `jac`, J) at (y + eps dy, parameters + eps their tangents)."""
    yp, scp, wp, vp = work[4], work[6], work[7], work[8]
    for i in range(y.shape[0]):
        yp[i] = y[i] + eps * dy[i]
    for i in range(sc.shape[0]):
        scp[i] = sc[i] + eps * dsc[i]
    for i in range(walls.shape[0]):
        for j in range(walls.shape[1]):
            wp[i, j] = walls[i, j] + eps * dwalls[i, j]
    for i in range(valves.shape[0]):
        for j in range(valves.shape[1]):
            vp[i, j] = valves[i, j] + eps * dvalves[i, j]
    _field(t, yp, scp, wp, vp, cfg, f, J, work[9], work[10], work[11], work[12], work[13], jac)


@_jit
def _stage_state(y, ks, s, out):
    """The stage state y + sum_j<s a_sj k_j of a Rodas4 step into `out`."""
    for i in range(y.shape[0]):
        acc = y[i]
        for j in range(s):
            acc += A_[s, j] * ks[j, i]
        out[i] = acc


@_jit
def _tangent_shared(t, h, y, ks, J, sc, walls, valves, cfg, work):
    """What every direction's tangent of an accepted step shares: the stages' Jacobians
    Js[s] (Js[0] = J, the step's), the second derivatives Ks[s] = d(df/dy)/dy along k_s and
    Kt = d(df/dy)/dt (one-sided differences of `FD_STEP`)."""
    n = y.shape[0]
    f, yi, Jp = work[0], work[1], work[2]
    Js, Ks, Kt = work[14], work[15], work[16]
    zero = work[19], work[20], work[21]
    Js[0] = J
    for s in range(1, 6):
        _stage_state(y, ks, s, yi)
        _field(t + C_[s] * h, yi, sc, walls, valves, cfg, f, Js[s], work[9], work[10],
               work[11], work[12], work[13], True)  # fmt: skip
    for s in range(6):
        eps = _fd_eps(y, ks[s], sc, zero[0], walls, zero[1], valves, zero[2], FD_STEP)
        if eps == 0.0:
            Ks[s] = 0.0
            continue
        _field_along(t, y, ks[s], eps, sc, zero[0], walls, zero[1], valves, zero[2], cfg, f, Jp,
                     work, True)  # fmt: skip
        for i in range(n):
            for j in range(n):
                Ks[s, i, j] = (Jp[i, 1 + j] - J[i, 1 + j]) / eps
    dt = FD_STEP * (abs(t) + h)
    _field(t + dt, y, sc, walls, valves, cfg, f, Jp, work[9], work[10], work[11], work[12],
           work[13], True)  # fmt: skip
    for i in range(n):
        for j in range(n):
            Kt[i, j] = (Jp[i, 1 + j] - J[i, 1 + j]) / dt


@_jit
def _tangent_step(t, h, y, ks, fs, W, piv, dy, dsc, dwalls, dvalves, sc, walls, valves, cfg, dks,
                  dy_new, work):  # fmt: skip
    """The tangent of one accepted Rodas4 step (y, ks: its stages, fs: their f, W: the LU of
    I / (gamma h) - df/dy; `_tangent_shared` done) along (dy, dsc, dwalls, dvalves), h held:
    W dk_s = df_s + h d_s d(f_t) + sum_j c_sj dk_j / h + d(df/dy) k_s, with df_s = J_s dy_s +
    df/dtheta dtheta. The state part is exact (Js, Ks, Kt); the parameters' by one-sided
    differences from the step's own f and J (`PARAMETER_STEP`), skipped for a direction
    without one. dy_new: dy(t + h); dks (6, n): the stages' tangents."""
    n = y.shape[0]
    fp, Jp, yi, dyi = work[0], work[2], work[4], work[5]
    Js, Ks, Kt, dJ = work[14], work[15], work[16], work[17]
    zero_y = work[18]
    eps = _fd_eps(y, zero_y, sc, dsc, walls, dwalls, valves, dvalves, PARAMETER_STEP)
    theta = eps > 0.0
    if theta:  # d[f_t, df/dy] / dtheta and df/dtheta at the step's start
        _field_along(t, y, zero_y, eps, sc, dsc, walls, dwalls, valves, dvalves, cfg, fp, Jp,
                     work, True)  # fmt: skip
        for i in range(n):
            for j in range(n + 1):
                dJ[i, j] = (Jp[i, j] - Js[0, i, j]) / eps
    dft = work[22]  # d(f_t) = Kt dy + d(f_t)/dtheta
    for i in range(n):
        acc = dJ[i, 0] if theta else 0.0
        for j in range(n):
            acc += Kt[i, j] * dy[j]
        dft[i] = acc
    for s in range(6):
        for i in range(n):
            acc = dy[i]
            for j in range(s):
                acc += A_[s, j] * dks[j, i]
            dyi[i] = acc
        if theta:  # df/dtheta at the stage state
            if s > 0:
                _stage_state(y, ks, s, yi)
                _field_along(t + C_[s] * h, yi, zero_y, eps, sc, dsc, walls, dwalls, valves,
                             dvalves, cfg, fp, Jp, work, False)  # fmt: skip
            for i in range(n):
                fp[i] = (fp[i] - fs[s, i]) / eps
        for i in range(n):
            acc = 0.0
            for j in range(s):
                acc += CC_[s, j] * dks[j, i]
            r = h * D_[s] * dft[i] + acc / h
            for j in range(n):
                r += Js[s, i, 1 + j] * dyi[j] + Ks[s, i, j] * dy[j]
            if theta:
                r += fp[i]
                for j in range(n):
                    r += dJ[i, 1 + j] * ks[s, j]
            dks[s, i] = r
        _lu_solve(W, piv, dks[s])
    for i in range(n):
        v = dy[i]
        for j in range(5):
            v += A_[5, j] * dks[j, i]
        dy_new[i] = v + dks[5, i]


_NO_TIMES = (np.zeros(0), np.zeros(0, np.int64))


def _no_saves(n):
    return (*_NO_TIMES, np.zeros((0, n)))


@_jit
def _no_tangents(n):
    """`_rodas4`'s `tan` of no direction."""
    return (np.zeros((0, n)), np.zeros((0, N_SCALARS)), np.zeros((0, 3, 5)),
            np.zeros((0, 4, 2 + LAW_FIELDS)), np.zeros((0, n)), np.zeros((0, 0, n)))  # fmt: skip


def beat(model: Model, y0, rtol=1e-6, atol=1e-6, max_steps=20000):
    """One beat from `y0` (tau 0 to T): (y(T), attempted steps, ok)."""
    y, steps, ok = _rodas4(np.asarray(y0, np.float64), 0.0, model.period, rtol, atol,
                           max_steps, *model.args, *_no_saves(model.n),
                           _no_tangents(model.n))  # fmt: skip
    return y, int(steps), bool(ok)


# ---- SUNDIALS CVODE: the benchmarks' second native baseline ----------------------------


@_jit
def _field_into(tau, y, yp, sc, walls, valves, cfg):
    """CVODE's right-hand side: dy/dt written into `yp` (no Jacobian)."""
    _field(tau, y, sc, walls, valves, cfg, yp, np.zeros((0, 0)), *_workspace(y.shape[0]), False)


@_jit
def _jacobian_into(tau, y, jj, sc, walls, valves, cfg):
    """CVODE's Jacobian: df/dy written into `jj` (n, n), analytic."""
    n = y.shape[0]
    f, J = np.zeros(n), np.zeros((n, n + 1))
    _field(tau, y, sc, walls, valves, cfg, f, J, *_workspace(n), True)
    jj[:, :] = J[:, 1:]


def beat_cvode(model: Model, y0, rtol=1e-6, atol=1e-6, max_steps=100000):
    """One beat from `y0` with SUNDIALS CVODE (BDF orders 1-5, dense LU, this module's
    analytic Jacobian), through scikit-sundae: (y(T), steps, right-hand-side evaluations,
    ok). Each evaluation is a Python call into the compiled `_field_into` (~0.3 us of call
    overhead over 1.5 us of vector field). Needs scikit-sundae (the `bench` extra)."""
    from sksundae.cvode import CVODE

    args = model.args
    solver = CVODE(
        lambda t, y, yp: _field_into(t, y, yp, *args),
        jacfn=lambda t, y, yp, jj: _jacobian_into(t, y, jj, *args),
        method="BDF", rtol=rtol, atol=atol, max_num_steps=max_steps,
    )  # fmt: skip
    out = solver.solve(np.array([0.0, model.period]), np.asarray(y0, np.float64))
    # a two-point span returns every internal step, so the steps are the rows less the start
    return np.array(out.y[-1]), len(out.t) - 1, int(out.nfev), bool(out.success)


def state_change(model: Model, y_old, y_new) -> float:
    """max |dy| / (|y_old| + scale), scale 1 ml, 1 ml/s, 0.01 cm^2(/s) (cvsjax's)."""
    return float(np.max(np.abs(y_new - y_old) / (np.abs(y_old) + model.scale)))


@_jit
def _brute(y0, tol, max_beats, min_beats, period, scale, rtol, atol, max_steps, sc, walls,
           valves, cfg):  # fmt: skip
    y = y0.copy()
    steps = 0
    ts, order, ys = np.zeros(0), np.zeros(0, np.int64), np.zeros((0, y0.shape[0]))
    tan = _no_tangents(y0.shape[0])
    for k in range(1, max_beats + 1):
        y1, s, ok = _rodas4(y, 0.0, period, rtol, atol, max_steps, sc, walls, valves, cfg,
                            ts, order, ys, tan)  # fmt: skip
        steps += s
        if not ok:
            return y, k, steps, -1
        change = np.max(np.abs(y1 - y) / (np.abs(y) + scale))
        if not math.isfinite(change):
            return y, k, steps, -1
        if change < tol and k >= min_beats:
            return y, k, steps, 1
        y = y1
    return y, max_beats, steps, 0


def steady_state_brute(model: Model, y0, tol=1e-6, rtol=1e-6, atol=1e-6, max_beats=300,
                       min_beats=2, max_steps=20000):  # fmt: skip
    """Brute force in one compiled loop, as `cvsjax.simulate(method="brute")`: beat by beat
    until a beat changes its start by < `tol`. Returns (that start state, beats, total
    steps, converged)."""
    y, k, steps, code = _brute(np.asarray(y0, np.float64), tol, max_beats, min_beats,
                               model.period, model.scale, rtol, atol, max_steps,
                               *model.args)  # fmt: skip
    return y, int(k), int(steps), code == 1


ANDERSON_MEMORY, ANDERSON_WARMUP = 5, 4


def _anderson_step(xs, gs, count):
    f = gs - xs
    d_f, d_g = f[1:] - f[:-1], gs[1:] - gs[:-1]
    valid = np.arange(d_f.shape[0]) >= d_f.shape[0] - (count - 1)
    d_f = np.where(valid[:, None], d_f, 0.0)
    gamma = np.linalg.lstsq(d_f.T, f[-1], rcond=None)[0]
    return gs[-1] - np.where(valid, gamma, 0.0) @ d_g


def steady_state_anderson(model: Model, y0, tol=1e-6, rtol=1e-6, atol=1e-6, max_beats=60,
                          max_steps=20000):  # fmt: skip
    """`cvsjax.solve.steady.anderson_loop`'s iteration (4 plain beats, then type-II Anderson of
    memory 5 on the reduced, scaled beat map; a failed beat restarts from the best state)
    over native beats. Returns (start state, beats, total steps, converged)."""
    keep = np.array([i for i in range(model.n) if i != 0])  # V_pu eliminated
    other = np.array([int(np.where(keep == i)[0][0]) for i in model.volume_idx if i != 0])
    y = np.asarray(y0, np.float64).copy()
    scale = np.abs(y[keep]) + model.scale[keep]
    xs = np.zeros((ANDERSON_MEMORY + 1, keep.size))
    gs = np.zeros_like(xs)
    count, steps = 0, 0
    best_y, best_c = y.copy(), math.inf
    for k in range(max_beats):
        y1, s, ok = beat(model, y, rtol, atol, max_steps)
        steps += s
        change = state_change(model, y, y1)
        ok = ok and math.isfinite(change) and bool(np.all(np.isfinite(y1)))
        if ok and change < tol:
            return y, k + 1, steps, True
        if ok and change < best_c:
            best_y, best_c = y.copy(), change
        if not ok and math.isinf(best_c):
            return y, k + 1, steps, False
        xs = np.concatenate([xs[1:], (y[keep] / scale)[None]])
        gs = np.concatenate([gs[1:], (y1[keep] / scale)[None]])
        count = min(count + 1, ANDERSON_MEMORY + 1)
        g = _anderson_step(xs, gs, count) if k + 1 > ANDERSON_WARMUP else gs[-1]
        z = g * scale
        y_next = np.insert(z, 0, model.v_total - np.sum(z[other]))
        if ok:
            y = y_next
        else:
            y, count = best_y.copy(), 0
    return y, max_beats, steps, False


# ---- cvsjax.NativeRodas4: native beats inside JAX -----------------------------------


@_jit
def _beats(y0, ts, rtol, atol, max_steps, sc, walls, valves, cfg, y1, ys, steps, ok):
    """Lanes of beats, each from tau 0 to its own T = 60 / HR, into y1 (B, n), ys
    (B, m, n), steps (B,), ok (B,)."""
    tan = _no_tangents(y0.shape[1])
    for k in range(y0.shape[0]):
        order = np.argsort(ts[k])
        y, s, reached = _rodas4(y0[k], 0.0, 60.0 / sc[k, HR], rtol[k], atol[k], max_steps,
                                sc[k], walls[k], valves[k], cfg, ts[k], order, ys[k],
                                tan)  # fmt: skip
        y1[k] = y
        steps[k] = s
        ok[k] = reached


@_jit
def _beat_tangents(y0, ts, rtol, atol, max_steps, sc, walls, valves, cfg, S, dsc, dwalls,
                   dvalves, ys, dys, rates):  # fmt: skip
    """One beat (tau 0 to T = 60 / HR) and its tangents along p directions: S (p, n) dy0 in,
    dy(T) out; dys (p, m, n), rates (m, n) out (`_rodas4`'s `tan`). Returns (y(T), steps,
    reached T)."""
    order = np.argsort(ts)
    tan = (S, dsc, dwalls, dvalves, rates, dys)
    return _rodas4(y0, 0.0, 60.0 / sc[HR], rtol, atol, max_steps, sc, walls, valves, cfg, ts,
                   order, ys, tan)  # fmt: skip


CORE_NDIM = (1, 1, 0, 0, 1, 2, 2)
"""Dimensions of one lane of each argument of `_host_beats`: y0, ts, rtol, atol, scalars,
walls, valves (the rest are batch dimensions)."""


def _threads(lanes: int) -> int:
    """Threads for `lanes` beats: one per core this process may run on (`sched_getaffinity`,
    so a process pinned to one core stays on it), at most one per lane."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(lanes, cores or 1))


def _as_lanes(arrays, core_ndims):
    """(the broadcast batch shape, each array as (lanes, *its core shape)): the batch
    dimensions that `vmap_method="expand_dims"` prepends, broadcast and flattened."""
    lead = np.broadcast_shapes(*(a.shape[: a.ndim - c] for a, c in zip(arrays, core_ndims)))
    flat = [np.ascontiguousarray(np.broadcast_to(a, lead + a.shape[a.ndim - c :]))
            .reshape((-1, *a.shape[a.ndim - c :])) for a, c in zip(arrays, core_ndims)]  # fmt: skip
    return lead, flat


_last: dict[bytes, tuple] = {}
"""The lanes of the last batched call, by their exact inputs -> their outputs."""


def _host_beats(cfg, max_steps, *arrays):
    """`jax.pure_callback`'s host side (vmap_method="expand_dims"): the arguments' batch
    dimensions broadcast, the lanes split over threads (the compiled loop releases the GIL).

    In a batch, a lane whose inputs are bit for bit those of a lane of the last batched call,
    or of another lane of this call, is answered from it: in a vmapped loop (the Anderson
    steady state of a cohort chunk) a converged lane keeps its state while the others go on,
    and would otherwise be integrated again every iteration; a chunk's padding lanes are one
    member. A single beat is always integrated (so timings are honest)."""
    global _last
    lead, flat = _as_lanes(arrays, CORE_NDIM)
    lanes, n, m = flat[0].shape[0], flat[0].shape[1], flat[1].shape[1]
    out = (np.zeros((lanes, n)), np.zeros((lanes, m, n)), np.zeros(lanes, np.int64),
           np.zeros(lanes, np.bool_))  # fmt: skip
    if lanes == 1:
        _run_lanes(cfg, max_steps, flat, out)
        return tuple(o.reshape(lead + o.shape[1:]) for o in out)
    keys = [b"".join([cfg.tobytes(), np.int64(max_steps).tobytes()]
                     + [x[k].tobytes() for x in flat]) for k in range(lanes)]  # fmt: skip
    last = _last
    first: dict[bytes, int] = {}  # each new input once: lanes with equal inputs share it
    for k, key in enumerate(keys):
        if key not in last:
            first.setdefault(key, k)
    if first:
        index = np.asarray(list(first.values()))
        new = tuple(o[index] for o in out)
        _run_lanes(cfg, max_steps, [x[index] for x in flat], new)
        last = dict(last)
        for j, key in enumerate(first):
            last[key] = tuple(o[j] for o in new)
    for k, key in enumerate(keys):
        for o, v in zip(out, last[key]):
            o[k] = v
    _last = {key: last[key] for key in keys}
    return tuple(o.reshape(lead + o.shape[1:]) for o in out)


def _run_lanes(cfg, max_steps, inputs, out):
    """`_beats` over the lanes of `inputs` into `out`, split over `_threads` threads."""
    lanes = inputs[0].shape[0]
    threads = _threads(lanes)
    bounds = np.linspace(0, lanes, threads + 1).astype(int)

    def run(a, b):
        _beats(*(x[a:b] for x in inputs[:4]), max_steps, *(x[a:b] for x in inputs[4:]), cfg,
               *(o[a:b] for o in out))  # fmt: skip

    if threads == 1:
        run(0, lanes)
    else:
        with concurrent.futures.ThreadPoolExecutor(threads) as pool:
            list(pool.map(run, bounds[:-1], bounds[1:]))


JACOBIAN_CORE_NDIM = (*CORE_NDIM, 2, 2, 3, 3)
"""One lane's dimensions of `_host_beat_jacobian`'s arguments: `CORE_NDIM`'s, then the
directions' dy0 (p, n), dscalars, dwalls, dvalves."""


def _host_beat_jacobian(cfg, max_steps, *arrays):
    """`jax.pure_callback`'s host side of `beat_jacobian` (vmap_method="expand_dims"): the
    batch dimensions broadcast are lanes, each one beat with all its directions
    (`_beat_tangents`); one lane's directions are split over the threads (each integrating
    the primal again). Returns (y(T), ys, steps, reached, dy(T) (p, n), dys (p, m, n),
    rates (m, n): d ys / d ts)."""
    lead, flat = _as_lanes(arrays, JACOBIAN_CORE_NDIM)
    lanes, n, m, p = flat[0].shape[0], flat[0].shape[1], flat[1].shape[1], flat[7].shape[1]
    out = (np.zeros((lanes, n)), np.zeros((lanes, m, n)), np.zeros(lanes, np.int64),
           np.zeros(lanes, np.bool_), np.zeros((lanes, p, n)), np.zeros((lanes, p, m, n)),
           np.zeros((lanes, m, n)))  # fmt: skip
    threads = _threads(lanes * max(p, 1))
    parts = max(1, min(p, threads // lanes)) if lanes < threads else 1
    edges = np.linspace(0, p, parts + 1).astype(int)
    work = [(k, a, b) for k in range(lanes) for a, b in zip(edges[:-1], edges[1:])]

    def run(k, a, b):
        y0, ts, rtol, atol, sc, walls, valves = (x[k] for x in flat[:7])
        S = flat[7][k, a:b].copy()
        ys, dys, rates = np.zeros((m, n)), np.zeros((b - a, m, n)), np.zeros((m, n))
        y, steps, ok = _beat_tangents(y0, ts, float(rtol), float(atol), max_steps, sc, walls,
                                      valves, cfg, S, flat[8][k, a:b], flat[9][k, a:b],
                                      flat[10][k, a:b], ys, dys, rates)  # fmt: skip
        if a == 0:
            out[0][k], out[1][k], out[2][k], out[3][k], out[6][k] = y, ys, steps, ok, rates
        out[4][k, a:b], out[5][k, a:b] = S, dys

    if len(work) == 1:
        run(*work[0])
    else:
        with concurrent.futures.ThreadPoolExecutor(threads) as pool:
            list(pool.map(lambda w: run(*w), work))
    return tuple(o.reshape(lead + o.shape[1:]) for o in out)


def beat_jacobian(params, smoothing, y0, ts, rtol, atol, max_steps, directions):
    """One smooth-law beat natively with its derivatives along p `directions` (dy0 (p, n),
    and the packed parameters' (p, scalars), (p, 3, 5), (p, 4, 2 + LAW_FIELDS)), traceable
    (jit, vmap): `solve_beat`'s outputs and (dy(T) (p, n), dys (p, m, n), d ys / d ts (m,
    n)), the exact derivatives of the discrete steps (`_tangent_step`)."""
    names = layout_of(params).names
    cfg = configuration(params.options, names)
    sc, walls, valves = pack(params, smoothing)
    dtype = jnp.float64
    args = [jnp.asarray(x, dtype) for x in (y0, ts, rtol, atol, sc, walls, valves, *directions)]
    n, m, p = len(names), ts.shape[-1], directions[0].shape[-2]
    shape = jax.ShapeDtypeStruct
    shapes = (shape((n,), dtype), shape((m, n), dtype), shape((), jnp.int64),
              shape((), jnp.bool_), shape((p, n), dtype), shape((p, m, n), dtype),
              shape((m, n), dtype))  # fmt: skip
    host = functools.partial(_host_beat_jacobian, cfg, int(max_steps))
    out = jax.pure_callback(host, shapes, *args, vmap_method="expand_dims")
    return out[:4], out[4:]


def pack(params, smoothing):
    """The packed (scalars, walls (3, 5), valves (4, 2 + LAW_FIELDS)) of a `Parameters` tree
    and a `Smoothing` (traceable: the native kernel's arguments)."""
    return _packed(_Fields(params), _Fields(smoothing), jnp.stack, params.options)


class _Fields:
    """`obj[name]` as `getattr(obj, name)` (for `_packed` on traced modules)."""

    def __init__(self, obj):
        self.obj = obj

    def __getitem__(self, name):
        return getattr(self.obj, name)


def solve_beat(params, smoothing, y0, ts, rtol, atol, max_steps):
    """One smooth-law beat from `y0` natively, traceable (jit, vmap; derivatives: see
    `cvsjax.solve.integrate`): `(y(T), states at ts (m, n), attempted steps, reached T)`."""
    names = layout_of(params).names
    cfg = configuration(params.options, names)
    sc, walls, valves = pack(params, smoothing)
    dtype = jnp.float64
    args = [jnp.asarray(x, dtype) for x in (y0, ts, rtol, atol, sc, walls, valves)]
    n, m = len(names), ts.shape[-1]
    shapes = (jax.ShapeDtypeStruct((n,), dtype), jax.ShapeDtypeStruct((m, n), dtype),
              jax.ShapeDtypeStruct((), jnp.int64), jax.ShapeDtypeStruct((), jnp.bool_))  # fmt: skip
    host = functools.partial(_host_beats, cfg, int(max_steps))
    return jax.pure_callback(host, shapes, *args, vmap_method="expand_dims")


__all__ = [
    "Model", "configuration", "state_names", "rhs", "jacobian", "beat", "beat_jacobian", "pack",
    "beat_cvode", "state_change", "steady_state_brute", "steady_state_anderson", "solve_beat",
]  # fmt: skip
