"""Independent NumPy/SciPy reference of the specified model (exact valve law).

Test oracle and speed baseline for cvsjax. It does not import cvsjax and shares no code with it:
it is written from the specification's sections 1-8 and 10 alone (MODEL.md, whose numbering
docs/model.md keeps).

The exact law has hard switches. Each valve carries a mode (Smith valves: open/closed; the
Paeme mitral aperture: moving/frozen); between mode changes the right-hand side is smooth and is
integrated by `scipy.integrate.solve_ivp` (implicit method, analytic Jacobian) with terminal
events, one event function per valve for the transition its current mode allows. At an event the
integration stops, the reset of that transition is applied (closing Smith valve: Q = 0; freezing
aperture: A = dc, dA_mt = 0), the modes of all valves are re-derived from the state with the
start-of-beat rule, and integration restarts. solve_ivp orders the roots found in one step by
time and stops at the earliest terminal one, so simultaneous sign changes are handled in order;
the re-derivation of all modes at a restart also catches a second crossing that fell within the
root tolerance of the first.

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
I_VPU, I_QMT, I_VLV, I_QAV, I_VAO, I_VVC, I_QTC, I_VRV, I_QPV, I_VPA, I_A, I_DA = range(12)
VOLUME_IDX = (I_VPU, I_VLV, I_VAO, I_VVC, I_VRV, I_VPA)
FLOW_IDX = (I_QMT, I_QAV, I_QTC, I_QPV)

# Scale of the steady-state test: 1 for volumes and flows, 0.01 for A_mt and dA_mt.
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

# Smith valves: state index of their flow
_SMITH = {
    "mt": I_QMT,
    "av": I_QAV,
    "tc": I_QTC,
    "pv": I_QPV,
}


def initial_state(params: dict) -> np.ndarray:
    """Smith's volumes scaled to V_total, flows 0, A = dc, dA = 0 (MODEL.md section 8)."""
    y = np.zeros(12)
    scale = float(params["V_total"]) / 1500.0
    for name, v in SMITH_VOLUMES.items():
        y[STATE_NAMES.index(name)] = v * scale
    y[I_A] = float(params["dc"])
    return y


class _Model:
    """Equations of MODEL.md sections 3-7 for one parameter set, scalar float arithmetic."""

    def __init__(self, params: dict):
        p = {k: (v if isinstance(v, str) else float(v)) for k, v in params.items()}
        self.p = p
        self.aperture = p.get("mitral", "heaviside") == "aperture"
        if p.get("mitral", "heaviside") not in ("aperture", "heaviside"):
            raise ValueError(f"mitral = {p['mitral']!r}")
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
        self.R = {v: p[f"R_{v}"] for v in ("mt", "av", "tc", "pv")}
        self.L = {v: p[f"L_{v}"] for v in ("mt", "av", "tc", "pv")}
        # Aperture: R(A) = r / (A+eps)^2, L(A) = l / (A+eps) in both forms.
        self.Ks, self.Amax, self.omega, self.D = p["Ks"], p["Amax"], p["omega"], p["D"]
        self.dc, self.eps = p["dc"], p["eps"]
        form = p.get("rl_form", "scaled")
        if form == "scaled":
            self.r_ap = p["R_mt"] * p["Amax"] ** 2
            self.l_ap = p["L_mt"] * p["Amax"]
        elif form == "poiseuille":
            # R = 8 pi mu l / A_m2^2 [Pa s/m^3], A_m2 = 1e-4 A_cm2; L = rho l / A_m2 [Pa s^2/m^3]
            self.r_ap = 8.0 * math.pi * p["mu"] * p["l_mt"] * 1e8 / MMHG_S_PER_ML_SI
            self.l_ap = p["rho"] * p["l_mt"] * 1e4 / MMHG_S_PER_ML_SI
        else:
            raise ValueError(f"rl_form = {form!r}")
        self._s = 0.5 * (self.V0_spt + self.Vd_spt)  # warm start of the septum solve
        self._dps_key, self._dps = None, None
        self._newton_iters = 100

    # ---- driver and ventricles ------------------------------------------------------------
    def driver(self, tau):
        return math.exp(-self.B * (tau - self.C) ** 2)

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
        """(P_pu, P_lv, P_ao, P_vc, P_rv, P_pa, V_spt, e) at beat time tau."""
        e = self.driver(tau)
        V_lv, V_rv = y[I_VLV], y[I_VRV]
        s, P_lvf, P_rvf = self.septum(V_lv, V_rv, e)[:3]
        P_peri = self.P0_pcd * math.expm1(self.lam_pcd * (V_lv + V_rv - self.V0_pcd)) + self.P_th
        return (
            self.E_pu * y[I_VPU] + self.P_th,
            P_lvf + P_peri,
            self.E_ao * y[I_VAO],
            self.E_vc * y[I_VVC],
            P_rvf + P_peri,
            self.E_pa * y[I_VPA] + self.P_th,
            s,
            e,
        )

    def valve_dps(self, tau, y):
        """Pressure differences dP = P_up - P_down of mt, av, tc, pv.

        The event functions of one step all ask for the same (tau, y): keep the last answer."""
        key = (tau, np.asarray(y, dtype=float).tobytes())
        if key != self._dps_key:
            P_pu, P_lv, P_ao, P_vc, P_rv, P_pa = self.pressures(tau, y)[:6]
            self._dps = (P_pu - P_lv, P_lv - P_ao, P_vc - P_rv, P_rv - P_pa)
            self._dps_key = key
        return self._dps

    # ---- right-hand side and Jacobian for fixed modes -------------------------------------
    def rhs(self, tau, y, modes):
        """modes: dict valve -> bool (Smith: open; 'ap': aperture moving)."""
        y = [float(v) for v in y]
        P_pu, P_lv, P_ao, P_vc, P_rv, P_pa = self.pressures(tau, y)[:6]
        Q_sys = (P_ao - P_vc) / self.R_sys
        Q_pul = (P_pa - P_pu) / self.R_pul
        dy = [0.0] * 12
        q = {}
        for v, iq, dP in (
            ("av", I_QAV, P_lv - P_ao),
            ("tc", I_QTC, P_vc - P_rv),
            ("pv", I_QPV, P_rv - P_pa),
        ):
            if modes[v]:
                Q = y[iq]
                dy[iq] = (dP - self.R[v] * Q) / self.L[v]
                q[v] = Q if Q > 0.0 else 0.0
            else:
                q[v] = 0.0
        dP = P_pu - P_lv
        Q = y[I_QMT]
        if self.aperture:
            A, dA = y[I_A], y[I_DA]
            Ae = A + self.eps
            if modes["ap"]:
                w2 = self.omega * self.omega
                dy[I_A] = dA
                dy[I_DA] = (
                    w2 * (self.Amax - A) * self.Ks * MMHG_PA * dP
                    - 2.0 * self.D * self.omega * dA
                    - w2 * A
                )
                dy[I_QMT] = (dP * Ae - self.r_ap * Q / Ae) / self.l_ap + Q * dA / Ae
            else:
                dy[I_QMT] = (dP * Ae - self.r_ap * Q / Ae) / self.l_ap
            q["mt"] = Q
        else:
            if modes["mt"]:
                dy[I_QMT] = (dP - self.R["mt"] * Q) / self.L["mt"]
                q["mt"] = Q if Q > 0.0 else 0.0
            else:
                q["mt"] = 0.0
        dy[I_VPU] = Q_pul - q["mt"]
        dy[I_VLV] = q["mt"] - q["av"]
        dy[I_VAO] = q["av"] - Q_sys
        dy[I_VVC] = Q_sys - q["tc"]
        dy[I_VRV] = q["tc"] - q["pv"]
        dy[I_VPA] = q["pv"] - Q_pul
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
        J = np.zeros((12, 12))
        # d(pressure)/d(state) as sparse dicts
        gP = {
            "pu": {I_VPU: self.E_pu},
            "ao": {I_VAO: self.E_ao},
            "vc": {I_VVC: self.E_vc},
            "pa": {I_VPA: self.E_pa},
            "lv": {I_VLV: Plv_l, I_VRV: Plv_r},
            "rv": {I_VLV: Prv_l, I_VRV: Prv_r},
        }

        def gdiff(up, dn):
            g = dict(gP[up])
            for k, v in gP[dn].items():
                g[k] = g.get(k, 0.0) - v
            return g

        # q-derivatives: dq_v/dQ_v
        dq = {}
        for v, iq, up, dn in (
            ("av", I_QAV, "lv", "ao"),
            ("tc", I_QTC, "vc", "rv"),
            ("pv", I_QPV, "rv", "pa"),
        ):
            if modes[v]:
                for k, val in gdiff(up, dn).items():
                    J[iq, k] += val / self.L[v]
                J[iq, iq] = -self.R[v] / self.L[v]
                dq[v] = 1.0 if y[iq] > 0.0 else 0.0
            else:
                dq[v] = 0.0
        g_mt = gdiff("pu", "lv")
        if self.aperture:
            P_pu = self.E_pu * y[I_VPU] + self.P_th
            P_peri = (
                self.P0_pcd * math.expm1(self.lam_pcd * (V_lv + V_rv - self.V0_pcd)) + self.P_th
            )
            dP = P_pu - (P_lvf + P_peri)
            Q, A, dA = y[I_QMT], y[I_A], y[I_DA]
            Ae = A + self.eps
            mv = 1.0 if modes["ap"] else 0.0
            for k, val in g_mt.items():
                J[I_QMT, k] += val * Ae / self.l_ap
            J[I_QMT, I_QMT] = -self.r_ap / (self.l_ap * Ae) + mv * dA / Ae
            J[I_QMT, I_A] = (
                dP / self.l_ap + self.r_ap * Q / (self.l_ap * Ae * Ae) - mv * Q * dA / (Ae * Ae)
            )
            J[I_QMT, I_DA] = mv * Q / Ae
            if mv:
                w2 = self.omega * self.omega
                c = w2 * (self.Amax - A) * self.Ks * MMHG_PA
                J[I_A, I_DA] = 1.0
                for k, val in g_mt.items():
                    J[I_DA, k] += c * val
                J[I_DA, I_A] = -w2 * self.Ks * MMHG_PA * dP - w2
                J[I_DA, I_DA] = -2.0 * self.D * self.omega
            dq["mt"] = 1.0
        else:
            if modes["mt"]:
                for k, val in g_mt.items():
                    J[I_QMT, k] += val / self.L["mt"]
                J[I_QMT, I_QMT] = -self.R["mt"] / self.L["mt"]
                dq["mt"] = 1.0 if y[I_QMT] > 0.0 else 0.0
            else:
                dq["mt"] = 0.0
        # Q_sys = (E_ao V_ao - E_vc V_vc)/R_sys, Q_pul = (E_pa V_pa - E_pu V_pu)/R_pul
        gs = {I_VAO: self.E_ao / self.R_sys, I_VVC: -self.E_vc / self.R_sys}
        gp = {I_VPA: self.E_pa / self.R_pul, I_VPU: -self.E_pu / self.R_pul}
        for k, v in gp.items():
            J[I_VPU, k] += v
            J[I_VPA, k] -= v
        for k, v in gs.items():
            J[I_VAO, k] -= v
            J[I_VVC, k] += v
        J[I_VPU, I_QMT] -= dq["mt"]
        J[I_VLV, I_QMT] += dq["mt"]
        J[I_VLV, I_QAV] -= dq["av"]
        J[I_VAO, I_QAV] += dq["av"]
        J[I_VVC, I_QTC] -= dq["tc"]
        J[I_VRV, I_QTC] += dq["tc"]
        J[I_VRV, I_QPV] -= dq["pv"]
        J[I_VPA, I_QPV] += dq["pv"]
        return J

    # ---- modes and events -----------------------------------------------------------------
    def modes_from_state(self, tau, y):
        """Start-of-beat rule, also applied at every restart: Smith valve open iff dP > 0 or
        Q > 0 (a closed valve gets Q = 0); aperture moves iff dP > 0 or A > dc."""
        y = np.array(y, dtype=float)
        dps = dict(zip(("mt", "av", "tc", "pv"), self.valve_dps(tau, y)))
        modes = {}
        for v in ("av", "tc", "pv") + (() if self.aperture else ("mt",)):
            modes[v] = bool(dps[v] > 0.0 or y[_SMITH[v]] > 0.0)
            if not modes[v]:
                y[_SMITH[v]] = 0.0
        if self.aperture:
            modes["ap"] = bool(dps["mt"] > 0.0 or y[I_A] > self.dc)
        return modes, y

    def event_list(self, modes):
        """[(valve, kind, g(t, y), direction, crossed(g))] for the transitions now possible."""
        out = []
        idx = {"mt": 0, "av": 1, "tc": 2, "pv": 3}
        for v in ("av", "tc", "pv") + (() if self.aperture else ("mt",)):
            iq = _SMITH[v]
            if modes[v]:  # open -> closed when Q falls to 0
                out.append((v, "close", (lambda t, y, iq=iq: y[iq]), -1.0, lambda g: g <= 0.0))
            else:  # closed -> open when dP crosses 0 upwards
                out.append(
                    (
                        v,
                        "open",
                        (lambda t, y, i=idx[v]: self.valve_dps(t, y)[i]),
                        1.0,
                        lambda g: g > 0.0,
                    )
                )
        if self.aperture:
            if modes["ap"]:  # moving -> frozen when max(dP, A - dc) falls to 0
                out.append(
                    (
                        "ap",
                        "freeze",
                        lambda t, y: max(self.valve_dps(t, y)[0], y[I_A] - self.dc),
                        -1.0,
                        lambda g: g <= 0.0,
                    )
                )
            else:  # frozen -> moving when dP crosses 0 upwards
                out.append(
                    ("ap", "unfreeze", lambda t, y: self.valve_dps(t, y)[0], 1.0, lambda g: g > 0.0)
                )
        return out


def _make_event(g, direction):
    def ev(t, y):
        return g(t, y)

    ev.terminal = True
    ev.direction = direction
    return ev


def _beat(params, y0, t_eval, rtol, atol, method, max_segments=200):
    m = _Model(params)
    T = m.T
    t_eval = np.asarray([] if t_eval is None else t_eval, dtype=float)
    ys = np.full((t_eval.size, 12), np.nan)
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
                y_star[_SMITH[valve]] = 0.0
            elif kind == "freeze":
                y_star[I_A] = m.dc
                y_star[I_DA] = 0.0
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
    """Integrate ONE beat (beat-local time tau from 0 to T = 60/HR; the driver is
    exp(-B (tau - C)^2)) of the EXACT law from the start-of-beat state y0 (12,).

    Returns (y_end (12,), ys (len(t_eval), 12) on t_eval (times within [0, T]), number of RHS
    evaluations; the finite-difference Jacobian is not used: an analytic Jacobian is given to
    the implicit methods). Use `reference_beat_info` for steps, segments and the event log.
    """
    y1, ys, info = _beat(params, np.asarray(y0, dtype=float), t_eval, rtol, atol, method)
    return y1, ys, info["nfev"]


def reference_beat_info(params: dict, y0, t_eval=None, rtol=1e-10, atol=1e-10, method="Radau"):
    """As reference_beat, but returns (y_end, ys, info) with info = dict(steps, nfev, njev,
    nlu, segments, events = [(t, valve, 'open'|'close'|'freeze'|'unfreeze'), ...])."""
    return _beat(params, np.asarray(y0, dtype=float), t_eval, rtol, atol, method)


def state_change(y0, y1) -> float:
    """max_i |y1_i - y0_i| / (|y0_i| + s_i), s = 1 (volumes, flows), 0.01 (A_mt, dA_mt)."""
    y0 = np.asarray(y0, dtype=float)
    return float(np.max(np.abs(np.asarray(y1) - y0) / (np.abs(y0) + STATE_SCALE)))


def reference_steady_state(
    params: dict, y0, tol=1e-6, max_beats=300, rtol=1e-6, atol=1e-6, method="LSODA"
) -> tuple[np.ndarray, int]:
    """Beat by beat until state_change(y0, y1) < tol for one beat (y0 -> y1).

    Returns (the start-of-beat state of that last beat, beats used). If max_beats pass without
    convergence, warns and returns the start of the last beat with beats = max_beats.
    """
    y = np.asarray(y0, dtype=float)
    for n in range(1, max_beats + 1):
        y1, _, _ = _beat(params, y, None, rtol, atol, method)
        if state_change(y, y1) < tol:
            return y, n
        if n < max_beats:
            y = y1
    warnings.warn(
        f"steady state not reached in {max_beats} beats (last change {state_change(y, y1):.3g})",
        stacklevel=2,
    )
    return y, max_beats


def signals(params: dict, tau, y) -> dict:
    """Pressures, V_spt and the driver at beat times tau (1-D) for states y (n, 12)."""
    m = _Model(params)
    rows = np.array(
        [m.pressures(float(t), row) for t, row in zip(np.atleast_1d(tau), np.atleast_2d(y))]
    )
    names = ("P_pu", "P_lv", "P_ao", "P_vc", "P_rv", "P_pa", "V_spt", "e")
    return {k: rows[:, i] for i, k in enumerate(names)}
