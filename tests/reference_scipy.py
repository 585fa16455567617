"""Independent NumPy/SciPy reference of the specified model (exact valve law).

Test oracle and speed baseline for cvsjax. It does not import cvsjax and shares no code with it:
it is written from the specification's sections 1-8, 10 and 11.1-11.2 alone (MODEL.md, whose
numbering docs/model.md keeps): the paper's model, and its extension by active atria and the
aperture law on any valve; and from docs/model.md section 11.8 for Mynard's valve law.

The configuration comes from the parameter dict's options: `atria` ("none" or "active") and a
law per valve, `mitral`, `aortic`, `tricuspid`, `pulmonary` ("smith" or its synonym
"heaviside", "aperture" or "mynard"). The states are, in order (`state_names`): Smith's 10
of section 2; the mitral's own (A_mt, dA_mt of an aperture mitral: the 12 of section 2;
zeta_mt of a Mynard mitral); V_la, V_ra with active atria (section 11.1); then per valve in
the order av, tc, pv: A_v, dA_v of an aperture valve (section 11.2), zeta_v of a Mynard
valve (11.8). A Mynard valve has one mode (its rates are continuous in dP): no events.

The exact law has hard switches. Each valve carries a mode (Smith valves: open/closed; aperture
valves: moving/frozen); between mode changes the right-hand side is smooth and is integrated by
`scipy.integrate.solve_ivp` (implicit method, analytic Jacobian) with terminal events, one event
function per valve for the transition its current mode allows. At an event the integration
stops, the reset of that transition is applied (closing Smith valve: Q = 0; freezing aperture:
A = dc, dA = 0), the modes of all valves are re-derived from the state with the start-of-beat
rule, and integration restarts. solve_ivp orders the roots found in one step by time and stops
at the earliest terminal one, so simultaneous sign changes are handled in order; the
re-derivation of all modes at a restart also catches a second crossing that fell within the
root tolerance of the first.

Readings of the specification made here:
- With active atria both activations are periodic: e = exp(-B d^2) and a = exp(-B_a d_a^2) with
  d = ((tau - C + T/2) mod T) - T/2 and d_a the same about C - AV_delay (11.1); without atria
  the ventricular driver is the literal exp(-B (tau - C)^2) of section 3.
- The R/L form `poiseuille` has a length for the mitral valve only (l_mt): the other aperture
  valves always use the scaled form R_v0 (Amax_v / (A + eps))^2, L_v0 Amax_v / (A + eps).

The RHS works on Python floats (the solver calls it with one state at a time): at this size
scalar `math` is several times faster than NumPy. Parameters are the flat dict of
`cvsjax.preset(name).to_dict()`.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

STATE_NAMES = (
    "V_pu",
    "Q_mt",
    "V_lv",
    "Q_av",
    "V_ao",
    "V_vc",
    "Q_tc",
    "V_rv",
    "Q_pv",
    "V_pa",
    "A_mt",
    "dA_mt",
)
"""The 12 states of the paper's configurations (section 2), the first 12 of every one."""
I_VPU, I_QMT, I_VLV, I_QAV, I_VAO, I_VVC, I_QTC, I_VRV, I_QPV, I_VPA, I_A, I_DA = range(12)
VOLUME_IDX = (I_VPU, I_VLV, I_VAO, I_VVC, I_VRV, I_VPA)
FLOW_IDX = (I_QMT, I_QAV, I_QTC, I_QPV)

# Scale of the steady-state test: 1 for volumes and flows, 0.01 for areas and their rates.
STATE_SCALE = np.array([1.0] * 10 + [0.01, 0.01])

MMHG_PA = 133.322  # Pa per mmHg
MMHG_S_PER_ML_SI = 1.33322e8  # Pa s/m^3 per mmHg s/ml (also Pa s^2/m^3 per mmHg s^2/ml)

# Smith 2004 initial volumes (MODEL.md section 8), sum exactly 1500 ml.
SMITH_VOLUMES = {
    "V_lv": 94.6812,
    "V_ao": 133.3381,
    "V_vc": 329.7803,
    "V_rv": 90.7302,
    "V_pa": 43.0123,
    "V_pu": 808.4579,
}
# Active atria start with 50 ml each, taken from the veins that feed them (the split is free:
# the steady state does not depend on it, section 11.1).
ATRIAL_START = {"V_la": ("V_pu", 50.0), "V_ra": ("V_vc", 50.0)}

VALVES = ("mt", "av", "tc", "pv")
LAW_OPTION = {"mt": "mitral", "av": "aortic", "tc": "tricuspid", "pv": "pulmonary"}
LAW_NAMES = {"smith": "smith", "heaviside": "smith", "aperture": "aperture", "mynard": "mynard"}
DYN_CM2_PER_MMHG = 1333.22
"""1 mmHg in dyn/cm^2 (Mynard's B and L are in CGS units)."""


def _law(params: dict, valve: str) -> str:
    name = params.get(LAW_OPTION[valve], "heaviside")
    if name not in LAW_NAMES:
        raise ValueError(f"{LAW_OPTION[valve]} = {name!r}")
    return LAW_NAMES[name]


def _atria(params: dict) -> bool:
    atria = params.get("atria", "none")
    if atria not in ("none", "active"):
        raise ValueError(f"atria = {atria!r}")
    return atria == "active"


def aperture_name(name: str, valve: str) -> str:
    """The mitral's aperture parameters keep section 8's names (Ks), the others carry the
    valve's suffix (Ks_av), section 11.2."""
    return name if valve == "mt" else f"{name}_{valve}"


def state_names(params: dict) -> tuple[str, ...]:
    """The states of the configuration of `params`, in order (see the module's docstring)."""

    def own(v):
        own = {"aperture": (f"A_{v}", f"dA_{v}"), "mynard": (f"zeta_{v}",)}
        return own.get(_law(params, v), ())

    names = STATE_NAMES[:10] + own("mt") + (("V_la", "V_ra") if _atria(params) else ())
    for v in VALVES[1:]:
        names += own(v)
    return names


def volume_names(params: dict) -> tuple[str, ...]:
    """The chamber volumes (six, eight with atria): their sum is V_total."""
    return tuple(n for n in state_names(params) if n.startswith("V_"))


def state_scale(names) -> np.ndarray:
    """1 for volumes and flows, 0.01 for areas, their rates and opening states."""
    return np.array([0.01 if n.startswith(("A_", "dA_", "zeta_")) else 1.0 for n in names])


def initial_state(params: dict) -> np.ndarray:
    """Smith's volumes scaled to V_total, flows 0, A = dc, dA = 0 (MODEL.md section 8); active
    atria take ATRIAL_START's volumes from the veins."""
    names = state_names(params)
    volumes = dict(SMITH_VOLUMES)
    for atrium, (vein, v) in ATRIAL_START.items():
        if atrium in names:
            volumes[atrium] = v
            volumes[vein] -= v
    y = np.zeros(len(names))
    scale = float(params["V_total"]) / 1500.0
    for name, v in volumes.items():
        y[names.index(name)] = v * scale
    for valve in VALVES:
        if f"A_{valve}" in names:
            y[names.index(f"A_{valve}")] = float(params[aperture_name("dc", valve)])
    return y


class _Model:
    """Equations of MODEL.md sections 3-7 and 11.1-11.2 for one parameter set, scalar float
    arithmetic."""

    def __init__(self, params: dict):
        p = {k: (v if isinstance(v, str) else float(v)) for k, v in params.items()}
        self.p = p
        self.names = state_names(p)
        self.n = len(self.names)
        self.i = {name: k for k, name in enumerate(self.names)}
        self.law = {v: _law(p, v) for v in VALVES}
        self.aperture = self.law["mt"] == "aperture"
        self.atria = _atria(p)
        self.T = 60.0 / p["HR"]
        self.B, self.C = p["B"], p["C"]
        for x in ("lvf", "rvf", "spt"):
            setattr(self, f"Ees_{x}", p[f"Ees_{x}"])
            setattr(self, f"Vd_{x}", p[f"Vd_{x}"])
            setattr(self, f"V0_{x}", p[f"V0_{x}"])
            setattr(self, f"lam_{x}", p[f"lambda_{x}"])
            setattr(self, f"P0_{x}", p[f"P0_{x}"])
        self.V0_pcd, self.lam_pcd, self.P0_pcd = p["V0_pcd"], p["lambda_pcd"], p["P0_pcd"]
        self.E_ao, self.E_vc, self.E_pa, self.E_pu = p["E_ao"], p["E_vc"], p["E_pa"], p["E_pu"]
        self.R_sys, self.R_pul, self.P_th = p["R_sys"], p["R_pul"], p["P_th"]
        self.R = {v: p[f"R_{v}"] for v in VALVES}
        self.L = {v: p[f"L_{v}"] for v in VALVES}
        self.eps = p["eps"]
        # The chambers at each valve's ends (the atria, when active, sit before mt and tc).
        left, right = ("la", "ra") if self.atria else ("pu", "vc")
        self.ends = {
            "mt": (left, "lv"),
            "av": ("lv", "ao"),
            "tc": (right, "rv"),
            "pv": ("rv", "pa"),
        }
        self.iq = {v: self.i[f"Q_{v}"] for v in VALVES}
        # Aperture valves: R(A) = r / (A+eps)^2, L(A) = l / (A+eps) in both forms.
        self.ap = {}
        # Mynard valves (11.8): B = rho / (2 A^2), L = rho l_eff / A in CGS, taken to mmHg
        self.my = {}
        for v in VALVES:
            if self.law[v] != "mynard":
                continue
            g = {f: p[f"{f}_{v}"] for f in ("K_vo", "K_vc", "dP_open", "dP_close", "M_st",
                                            "M_rg", "A_ann", "l_eff")}  # fmt: skip
            rho = 1e-3 * p["rho"]  # g/cm^3
            g.update(cb=rho / 2.0 / DYN_CM2_PER_MMHG, cl=rho * g["l_eff"] / DYN_CM2_PER_MMHG,
                     iz=self.i[f"zeta_{v}"])  # fmt: skip
            self.my[v] = g
        form = p.get("rl_form", "scaled")
        if form not in ("scaled", "poiseuille"):
            raise ValueError(f"rl_form = {form!r}")
        for v in VALVES:
            if self.law[v] != "aperture":
                continue
            Ks, Amax, omega, D, dc = (
                p[aperture_name(n, v)] for n in ("Ks", "Amax", "omega", "D", "dc")
            )
            if form == "poiseuille" and v == "mt":
                # R = 8 pi mu l / A_m2^2 [Pa s/m^3], A_m2 = 1e-4 A_cm2;
                # L = rho l / A_m2 [Pa s^2/m^3]
                r = 8.0 * math.pi * p["mu"] * p["l_mt"] * 1e8 / MMHG_S_PER_ML_SI
                ell = p["rho"] * p["l_mt"] * 1e4 / MMHG_S_PER_ML_SI
            else:
                r, ell = self.R[v] * Amax**2, self.L[v] * Amax
            self.ap[v] = dict(Ks=Ks, Amax=Amax, omega=omega, D=D, dc=dc, r=r, l=ell,
                              ia=self.i[f"A_{v}"], ida=self.i[f"dA_{v}"])  # fmt: skip
        if self.atria:
            self.C_a, self.B_a = p["C"] - p["AV_delay"], p["B_a"]
            self.atrium = {
                x: (p[f"E_pass_{x}"], p[f"E_act_{x}"], p[f"V0_{x}"], self.i[f"V_{x}"])
                for x in ("la", "ra")
            }
            self.R_pula, self.R_vcra = p["R_pula"], p["R_vcra"]
        # Resistive connections: (name, up, down, R)
        self.resistances = [("Q_sys", "ao", "vc", self.R_sys), ("Q_pul", "pa", "pu", self.R_pul)]
        if self.atria:
            self.resistances += [
                ("Q_pula", "pu", "la", self.R_pula),
                ("Q_vcra", "vc", "ra", self.R_vcra),
            ]
        self.iv = {x: self.i[f"V_{x}"] for x in ("pu", "lv", "ao", "vc", "rv", "pa")}
        if self.atria:
            self.iv.update(la=self.i["V_la"], ra=self.i["V_ra"])
        self._s = 0.5 * (self.V0_spt + self.Vd_spt)  # warm start of the septum solve
        self._dps_key, self._dps = None, None
        self._newton_iters = 100

    # ---- drivers and ventricles -----------------------------------------------------------
    def _wrapped(self, tau, centre):
        """tau - centre on the beat's circle, in [-T/2, T/2)."""
        return (tau - centre + 0.5 * self.T) % self.T - 0.5 * self.T

    def driver(self, tau):
        if self.atria:  # periodic with active atria (section 11.1)
            return math.exp(-self.B * self._wrapped(tau, self.C) ** 2)
        return math.exp(-self.B * (tau - self.C) ** 2)

    def atrial_activation(self, tau):
        return math.exp(-self.B_a * self._wrapped(tau, self.C_a) ** 2)

    def septum(self, V_lv, V_rv, e):
        """V_spt and the free-wall pressures with their slopes; Newton to round-off."""
        Ees_l, Vd_l, V0_l, lam_l, P0_l = (
            self.Ees_lvf,
            self.Vd_lvf,
            self.V0_lvf,
            self.lam_lvf,
            self.P0_lvf,
        )
        Ees_r, Vd_r, V0_r, lam_r, P0_r = (
            self.Ees_rvf,
            self.Vd_rvf,
            self.V0_rvf,
            self.lam_rvf,
            self.P0_rvf,
        )
        Ees_s, Vd_s, V0_s, lam_s, P0_s = (
            self.Ees_spt,
            self.Vd_spt,
            self.V0_spt,
            self.lam_spt,
            self.P0_spt,
        )
        ie = 1.0 - e
        s = self._s
        for _ in range(self._newton_iters):
            a = V_lv - s
            b = V_rv + s
            xs = ie * P0_s * math.exp(lam_s * (s - V0_s))
            xa = ie * P0_l * math.exp(lam_l * (a - V0_l))
            xb = ie * P0_r * math.exp(lam_r * (b - V0_r))
            P_s = e * Ees_s * (s - Vd_s) + xs - ie * P0_s
            P_l = e * Ees_l * (a - Vd_l) + xa - ie * P0_l
            P_r = e * Ees_r * (b - Vd_r) + xb - ie * P0_r
            dP_s = e * Ees_s + lam_s * xs
            dP_l = e * Ees_l + lam_l * xa
            dP_r = e * Ees_r + lam_r * xb
            F = P_s - P_l + P_r
            dF = dP_s + dP_l + dP_r
            ds = F / dF
            # Newton converges quadratically: a correction at round-off means s is exact to
            # round-off, and so are the pressures evaluated at it.
            if abs(ds) <= 1e-14 * (1.0 + abs(s)):
                self._s = s
                return s, P_l, P_r, dP_l, dP_r, dF
            if ds > 20.0:
                ds = 20.0
            elif ds < -20.0:
                ds = -20.0
            s -= ds

        # Newton did not meet the round-off test (it should not happen): bracket and polish.
        def resid(x):
            a, b = V_lv - x, V_rv + x
            return (
                e * Ees_s * (x - Vd_s)
                + ie * P0_s * math.expm1(lam_s * (x - V0_s))
                - e * Ees_l * (a - Vd_l)
                - ie * P0_l * math.expm1(lam_l * (a - V0_l))
                + e * Ees_r * (b - Vd_r)
                + ie * P0_r * math.expm1(lam_r * (b - V0_r))
            )

        if not math.isfinite(s):
            s = self._s
        lo, hi = s - 1.0, s + 1.0
        while resid(lo) > 0:
            lo -= 2.0 * (hi - lo)
        while resid(hi) < 0:
            hi += 2.0 * (hi - lo)
        s = brentq(resid, lo, hi, xtol=1e-15, rtol=1e-15, maxiter=500)
        self._s = s
        a, b = V_lv - s, V_rv + s
        xs = ie * P0_s * math.exp(lam_s * (s - V0_s))
        xa = ie * P0_l * math.exp(lam_l * (a - V0_l))
        xb = ie * P0_r * math.exp(lam_r * (b - V0_r))
        P_l = e * Ees_l * (a - Vd_l) + xa - ie * P0_l
        P_r = e * Ees_r * (b - Vd_r) + xb - ie * P0_r
        dP_l = e * Ees_l + lam_l * xa
        dP_r = e * Ees_r + lam_r * xb
        dF = e * Ees_s + lam_s * xs + dP_l + dP_r
        return s, P_l, P_r, dP_l, dP_r, dF

    def pressures(self, tau, y):
        """Chamber name -> pressure at beat time tau, with V_spt and the drivers e, e_a."""
        e = self.driver(tau)
        V_lv, V_rv = y[I_VLV], y[I_VRV]
        s, P_lvf, P_rvf = self.septum(V_lv, V_rv, e)[:3]
        P_peri = self.P0_pcd * math.expm1(self.lam_pcd * (V_lv + V_rv - self.V0_pcd)) + self.P_th
        P = {
            "pu": self.E_pu * y[I_VPU] + self.P_th,
            "lv": P_lvf + P_peri,
            "ao": self.E_ao * y[I_VAO],
            "vc": self.E_vc * y[I_VVC],
            "rv": P_rvf + P_peri,
            "pa": self.E_pa * y[I_VPA] + self.P_th,
            "V_spt": s,
            "e": e,
        }
        if self.atria:
            a = self.atrial_activation(tau)
            for x, (E_pass, E_act, V0, iv) in self.atrium.items():
                P[x] = (E_pass + E_act * a) * (y[iv] - V0) + self.P_th
            P["e_a"] = a
        return P

    def valve_dps(self, tau, y):
        """Pressure differences dP = P_up - P_down of mt, av, tc, pv.

        The event functions of one step all ask for the same (tau, y): keep the last answer."""
        key = (tau, np.asarray(y, dtype=float).tobytes())
        if key != self._dps_key:
            P = self.pressures(tau, y)
            self._dps = tuple(P[self.ends[v][0]] - P[self.ends[v][1]] for v in VALVES)
            self._dps_key = key
        return self._dps

    # ---- right-hand side and Jacobian for fixed modes -------------------------------------
    def rhs(self, tau, y, modes):
        """modes: dict valve -> bool (Smith valve: open; aperture valve: moving)."""
        y = [float(v) for v in y]
        P = self.pressures(tau, y)
        dy = [0.0] * self.n
        q = {}
        for v in VALVES:
            up, dn = self.ends[v]
            dP = P[up] - P[dn]
            iq = self.iq[v]
            Q = y[iq]
            if self.law[v] == "aperture":
                ap = self.ap[v]
                A, dA = y[ap["ia"]], y[ap["ida"]]
                Ae = A + self.eps
                flow = (dP * Ae - ap["r"] * Q / Ae) / ap["l"]
                if modes[v]:
                    w = ap["omega"]
                    w2 = w * w
                    dy[ap["ia"]] = dA
                    dy[ap["ida"]] = (
                        w2 * (ap["Amax"] - A) * ap["Ks"] * MMHG_PA * dP
                        - 2.0 * ap["D"] * w * dA
                        - w2 * A
                    )
                    flow += Q * dA / Ae
                dy[iq] = flow
                q[v] = Q  # not gated: the chambers see the signed flow
            elif self.law[v] == "mynard":
                g = self.my[v]
                z = y[g["iz"]]
                Ae = (g["M_rg"] + (g["M_st"] - g["M_rg"]) * z) * g["A_ann"] + self.eps
                dy[iq] = (dP * Ae - g["cb"] * Q * abs(Q) / Ae) / g["cl"]
                dy[g["iz"]] = ((1.0 - z) * g["K_vo"] * max(dP - g["dP_open"], 0.0)
                               + z * g["K_vc"] * min(dP - g["dP_close"], 0.0))  # fmt: skip
                q[v] = Q  # the chambers see the signed flow
            elif modes[v]:
                dy[iq] = (dP - self.R[v] * Q) / self.L[v]
                q[v] = Q if Q > 0.0 else 0.0
            else:
                q[v] = 0.0
        iv = self.iv
        for v in VALVES:
            up, dn = self.ends[v]
            dy[iv[up]] -= q[v]
            dy[iv[dn]] += q[v]
        for _, up, dn, R in self.resistances:
            f = (P[up] - P[dn]) / R
            dy[iv[up]] -= f
            dy[iv[dn]] += f
        return np.array(dy)

    def jac(self, tau, y, modes):
        y = [float(v) for v in y]
        e = self.driver(tau)
        V_lv, V_rv = y[I_VLV], y[I_VRV]
        s, P_lvf, P_rvf, dPl, dPr, dF = self.septum(V_lv, V_rv, e)
        # implicit function theorem: ds/dV_lv = dPl/dF, ds/dV_rv = -dPr/dF
        ds_l, ds_r = dPl / dF, -dPr / dF
        dpcd = self.lam_pcd * self.P0_pcd * math.exp(self.lam_pcd * (V_lv + V_rv - self.V0_pcd))
        # gradients of P_lv and P_rv w.r.t. (V_lv, V_rv)
        Plv_l, Plv_r = dPl * (1.0 - ds_l) + dpcd, -dPl * ds_r + dpcd
        Prv_l, Prv_r = dPr * ds_l + dpcd, dPr * (1.0 + ds_r) + dpcd
        J = np.zeros((self.n, self.n))
        # d(pressure)/d(state) as sparse dicts
        gP = {
            "pu": {I_VPU: self.E_pu},
            "ao": {I_VAO: self.E_ao},
            "vc": {I_VVC: self.E_vc},
            "pa": {I_VPA: self.E_pa},
            "lv": {I_VLV: Plv_l, I_VRV: Plv_r},
            "rv": {I_VLV: Prv_l, I_VRV: Prv_r},
        }
        if self.atria:
            a = self.atrial_activation(tau)
            for x, (E_pass, E_act, _, iv) in self.atrium.items():
                gP[x] = {iv: E_pass + E_act * a}

        def gdiff(up, dn):
            g = dict(gP[up])
            for k, v in gP[dn].items():
                g[k] = g.get(k, 0.0) - v
            return g

        dps = (
            self.valve_dps(tau, y)
            if any(law in ("aperture", "mynard") for law in self.law.values())
            else None
        )
        # flow seen by the chambers through each valve: gradient as a sparse dict
        seen = {}
        for k_v, v in enumerate(VALVES):
            up, dn = self.ends[v]
            g = gdiff(up, dn)
            iq = self.iq[v]
            if self.law[v] == "aperture":
                ap = self.ap[v]
                ia, ida, r, ell = ap["ia"], ap["ida"], ap["r"], ap["l"]
                dP = dps[k_v]
                Q, A, dA = y[iq], y[ia], y[ida]
                Ae = A + self.eps
                mv = 1.0 if modes[v] else 0.0
                for k, val in g.items():
                    J[iq, k] += val * Ae / ell
                J[iq, iq] = -r / (ell * Ae) + mv * dA / Ae
                J[iq, ia] = dP / ell + r * Q / (ell * Ae * Ae) - mv * Q * dA / (Ae * Ae)
                J[iq, ida] = mv * Q / Ae
                if mv:
                    w = ap["omega"]
                    w2 = w * w
                    c = w2 * (ap["Amax"] - A) * ap["Ks"] * MMHG_PA
                    J[ia, ida] = 1.0
                    for k, val in g.items():
                        J[ida, k] += c * val
                    J[ida, ia] = -w2 * ap["Ks"] * MMHG_PA * dP - w2
                    J[ida, ida] = -2.0 * ap["D"] * w
                seen[v] = {iq: 1.0}
            elif self.law[v] == "mynard":
                my = self.my[v]
                iz, dP, Q = my["iz"], dps[k_v], y[iq]
                z = y[iz]
                dA = (my["M_st"] - my["M_rg"]) * my["A_ann"]  # dA_eff / dzeta
                Ae = (my["M_rg"] * my["A_ann"] + dA * z) + self.eps
                cb, cl = my["cb"], my["cl"]
                for k, val in g.items():
                    J[iq, k] += val * Ae / cl
                J[iq, iq] = -2.0 * cb * abs(Q) / (Ae * cl)
                J[iq, iz] = (dP + cb * Q * abs(Q) / (Ae * Ae)) * dA / cl
                opening = dP > my["dP_open"]
                closing = dP < my["dP_close"]
                slope = ((1.0 - z) * my["K_vo"] if opening else 0.0) + (
                    z * my["K_vc"] if closing else 0.0
                )
                for k, val in g.items():
                    J[iz, k] += slope * val
                J[iz, iz] = -my["K_vo"] * max(dP - my["dP_open"], 0.0) + my["K_vc"] * min(
                    dP - my["dP_close"], 0.0
                )
                seen[v] = {iq: 1.0}
            elif modes[v]:
                for k, val in g.items():
                    J[iq, k] += val / self.L[v]
                J[iq, iq] = -self.R[v] / self.L[v]
                seen[v] = {iq: 1.0 if y[iq] > 0.0 else 0.0}
            else:
                seen[v] = {}
        iv = self.iv
        flows = [(seen[v], *self.ends[v]) for v in VALVES]
        for _, up, dn, R in self.resistances:
            flows.append(({k: val / R for k, val in gdiff(up, dn).items()}, up, dn))
        for g, up, dn in flows:
            for k, val in g.items():
                J[iv[up], k] -= val
                J[iv[dn], k] += val
        return J

    # ---- modes and events -----------------------------------------------------------------
    def modes_from_state(self, tau, y):
        """Start-of-beat rule, also applied at every restart: Smith valve open iff dP > 0 or
        Q > 0 (a closed valve gets Q = 0); aperture moves iff dP > 0 or A > dc."""
        y = np.array(y, dtype=float)
        dps = dict(zip(VALVES, self.valve_dps(tau, y)))
        modes = {}
        for v in VALVES:
            if self.law[v] == "mynard":
                modes[v] = True  # one mode
            elif self.law[v] == "aperture":
                modes[v] = bool(dps[v] > 0.0 or y[self.ap[v]["ia"]] > self.ap[v]["dc"])
            else:
                modes[v] = bool(dps[v] > 0.0 or y[self.iq[v]] > 0.0)
                if not modes[v]:
                    y[self.iq[v]] = 0.0
        return modes, y

    def event_list(self, modes):
        """[(valve, kind, g(t, y), direction, crossed(g))] for the transitions now possible."""
        out = []
        for k, v in enumerate(VALVES):
            dp = lambda t, y, k=k: self.valve_dps(t, y)[k]  # noqa: E731
            if self.law[v] == "mynard":
                continue  # no events
            if self.law[v] == "aperture":
                ia, dc = self.ap[v]["ia"], self.ap[v]["dc"]
                if modes[v]:  # moving -> frozen when max(dP, A - dc) falls to 0
                    g = lambda t, y, dp=dp, ia=ia, dc=dc: max(dp(t, y), y[ia] - dc)  # noqa: E731
                    out.append((v, "freeze", g, -1.0, lambda g: g <= 0.0))
                else:  # frozen -> moving when dP crosses 0 upwards
                    out.append((v, "unfreeze", dp, 1.0, lambda g: g > 0.0))
            elif modes[v]:  # open -> closed when Q falls to 0
                iq = self.iq[v]
                out.append((v, "close", (lambda t, y, iq=iq: y[iq]), -1.0, lambda g: g <= 0.0))
            else:  # closed -> open when dP crosses 0 upwards
                out.append((v, "open", dp, 1.0, lambda g: g > 0.0))
        return out


def _make_event(g, direction):
    def ev(t, y):
        return g(t, y)

    ev.terminal = True
    ev.direction = direction
    return ev


def _beat(params, y0, t_eval, rtol, atol, method, max_segments=200):
    m = _Model(params)
    if len(y0) != m.n:
        raise ValueError(f"y0 has {len(y0)} states; this configuration has {m.n}: {m.names}")
    T = m.T
    t_eval = np.asarray([] if t_eval is None else t_eval, dtype=float)
    ys = np.full((t_eval.size, m.n), np.nan)
    filled = np.zeros(t_eval.size, dtype=bool)
    modes, y = m.modes_from_state(0.0, y0)
    t = 0.0
    info = {"steps": 0, "nfev": 0, "njev": 0, "nlu": 0, "segments": 0, "events": []}
    use_jac = method in ("Radau", "BDF", "LSODA")
    dense = t_eval.size > 0  # the dense output costs ~15 %; without it, nudge by Euler steps
    while True:
        info["segments"] += 1
        if info["segments"] > max_segments:
            raise RuntimeError("too many event segments in one beat")
        evs = m.event_list(modes)
        md = dict(modes)
        kw = {"jac": (lambda tt, yy: m.jac(tt, yy, md))} if use_jac else {}
        sol = solve_ivp(
            lambda tt, yy: m.rhs(tt, yy, md),
            (t, T),
            y,
            method=method,
            rtol=rtol,
            atol=atol,
            events=[_make_event(g, d) for (_, _, g, d, _) in evs],
            dense_output=dense,
            **kw,
        )
        if sol.status < 0:
            raise RuntimeError(f"solve_ivp failed at t = {t}: {sol.message}")
        info["steps"] += len(sol.t) - 1
        info["nfev"] += sol.nfev
        info["njev"] += sol.njev
        info["nlu"] += sol.nlu
        if sol.status == 1:
            k = next(i for i, te in enumerate(sol.t_events) if len(te))
            valve, kind, g, _, crossed = evs[k]
            t_e = float(sol.t_events[k][0])
            # Make sure the restart state is past the crossing (brentq may stop a hair early).
            y_e = np.array(sol.y_events[k][0], dtype=float)
            t_star, y_star = t_e, y_e
            step = 4.0 * np.finfo(float).eps * max(abs(t_e), 1e-3)
            n = 0
            while not crossed(g(t_star, y_star)) and n < 60:
                t_star = min(t_e + step * 2.0**n, T)
                if dense:
                    y_star = sol.sol(t_star)
                else:  # an Euler step of length ~1e-16 T: its error is far below round-off
                    y_star = y_e + (t_star - t_e) * m.rhs(t_e, y_e, md)
                n += 1
            y_star = np.array(y_star, dtype=float)
            if kind == "close":
                y_star[m.iq[valve]] = 0.0
            elif kind == "freeze":
                y_star[m.ap[valve]["ia"]] = m.ap[valve]["dc"]
                y_star[m.ap[valve]["ida"]] = 0.0
            t_seg_end = t_star
        else:
            t_seg_end = T
            y_star = sol.y[:, -1].copy()
        # samples of this segment: [t, t_seg_end), plus T on the last segment
        sel = (~filled) & (t_eval <= t_seg_end if sol.status != 1 else t_eval < t_seg_end)
        if sel.any():
            ys[sel] = sol.sol(t_eval[sel]).T
            filled |= sel
        if sol.status != 1:
            break
        new_modes, y_star = m.modes_from_state(t_star, y_star)
        info["events"].append((float(t_star), valve, kind))
        if new_modes == modes and t_star <= t:
            # (A no-change restart with progress is harmless: e.g. a loose-tolerance closure
            # located where dP is still a hair above 0 leaves the valve open with Q = 0.)
            raise RuntimeError(f"event {valve} {kind} at t = {t_star} made no progress")
        modes, y, t = new_modes, y_star, t_star
        if T - t <= 1e-12 * T:
            sel = ~filled
            ys[sel] = y
            filled |= sel
            break
    return y_star, ys, info


def reference_beat(
    params: dict, y0, t_eval, rtol=1e-10, atol=1e-10, method="Radau"
) -> tuple[np.ndarray, np.ndarray, int]:
    """Integrate ONE beat (beat-local time tau from 0 to T = 60/HR) of the EXACT law from the
    start-of-beat state y0 (`state_names(params)` order: 12 states for the paper's
    configurations).

    Returns (y_end (n,), ys (len(t_eval), n) on t_eval (times within [0, T]), number of RHS
    evaluations; the finite-difference Jacobian is not used: an analytic Jacobian is given to
    the implicit methods). Use `reference_beat_info` for steps, segments and the event log.
    """
    y1, ys, info = _beat(params, np.asarray(y0, dtype=float), t_eval, rtol, atol, method)
    return y1, ys, info["nfev"]


def reference_beat_info(params: dict, y0, t_eval=None, rtol=1e-10, atol=1e-10, method="Radau"):
    """As reference_beat, but returns (y_end, ys, info) with info = dict(steps, nfev, njev,
    nlu, segments, events = [(t, valve, 'open'|'close'|'freeze'|'unfreeze'), ...])."""
    return _beat(params, np.asarray(y0, dtype=float), t_eval, rtol, atol, method)


def state_change(y0, y1, names=STATE_NAMES) -> float:
    """max_i |y1_i - y0_i| / (|y0_i| + s_i), s = 1 (volumes, flows), 0.01 (areas and their
    rates); `names` the states (`state_names(params)`)."""
    y0 = np.asarray(y0, dtype=float)
    return float(np.max(np.abs(np.asarray(y1) - y0) / (np.abs(y0) + state_scale(names))))


def reference_steady_state(
    params: dict, y0, tol=1e-6, max_beats=300, rtol=1e-6, atol=1e-6, method="LSODA"
) -> tuple[np.ndarray, int]:
    """Beat by beat until state_change(y0, y1) < tol for one beat (y0 -> y1).

    Returns (the start-of-beat state of that last beat, beats used). If max_beats pass without
    convergence, warns and returns the start of the last beat with beats = max_beats.
    """
    names = state_names(params)
    y = np.asarray(y0, dtype=float)
    for n in range(1, max_beats + 1):
        y1, _, _ = _beat(params, y, None, rtol, atol, method)
        if state_change(y, y1, names) < tol:
            return y, n
        if n < max_beats:
            y = y1
    warnings.warn(
        "steady state not reached in "
        f"{max_beats} beats (last change {state_change(y, y1, names):.3g})",
        stacklevel=2,
    )
    return y, max_beats


def signals(params: dict, tau, y) -> dict:
    """Pressures (P_pu, P_lv, P_ao, P_vc, P_rv, P_pa; P_la, P_ra with atria), V_spt and the
    drivers (e; e_a with atria) at beat times tau (1-D) for states y (n, len(state_names))."""
    m = _Model(params)
    out = {}
    for t, row in zip(np.atleast_1d(tau), np.atleast_2d(y)):
        for k, v in m.pressures(float(t), [float(x) for x in row]).items():
            name = k if k in ("V_spt", "e", "e_a") else f"P_{k}"
            out.setdefault(name, []).append(v)
    return {k: np.array(v) for k, v in out.items()}


def reference_rhs(params: dict, tau, y, modes=None):
    """(dy/dt, modes, y) of the exact law at beat time tau and state y: the modes by the
    start-of-beat rule unless given (dict valve -> bool), y with the flows of closed Smith
    valves set to 0 as that rule does."""
    m = _Model(params)
    derived, y = m.modes_from_state(float(tau), np.asarray(y, dtype=float))
    modes = derived if modes is None else modes
    return m.rhs(float(tau), y, modes), modes, y
