"""The four controllers of paper §3 as six SISO loops (eq. 25-33).

Per axis i (x, y, z, phi, theta, psi), with the reference y*, y*_dot, y*_ddot:

    PID          u = K_P e + K_I int(e) + K_D e_dot
    i-PID        F_hat = y_ddot - a u_applied                          (26, ultra-local model h = 2)
                 u = -F_hat/a + y*_ddot/a + K_P e + K_I int(e) + K_D e_dot    (27)
    2-DOF i-PID  u = i-PID + G,  G = alpha K_P y* + beta K_D y*_dot     (28-29)
    hybrid       2-DOF i-PID on x, y, z (30-31), i-PID on phi, theta, psi (32), U = [u_x..u_psi] (33)

Sign convention.  The paper writes e = y - y*; with a > 0 (the sign of the input gain, as the
plant has) and positive gains that law would be unstable (the closed loop is
e_ddot = a (K_P e + ...) with e = y - y*).  We use **e = y* - y** so that all gains are positive;
the PD feed-forward keeps the paper's meaning, G = -alpha K'_P y* - beta K'_D y*_dot with the
paper's (negative) gains K' = -K.  The metrics use the paper's e_real = eta - r (only |e| counts).

u is dimensionless: tau_eta = K_T u (eq. 23, K_T = 40 per axis), i.e. u = 1 asks 40 N or 40 N m.

Dead-time predictor (not in the paper; ``predict_s`` = H per axis in the gains file, 0 = off, only
with the thrusters' model on, liva_fsw.core.thrust_response).  A thruster's thrust answers a new
command only after its dead time (~0.11 s) and spin-up: feedback on the error now acts on the
vehicle H later.  The i-PID's own model says how the axis moves meanwhile: y_ddot = F_hat +
a u_applied(s) (eq. 25), with F_hat held and u_applied(s) the thrust the commands already sent
will make (the model's forecast).  Integrated H ahead it gives y_p, y_dot_p; the PID terms act on
e_p = y*(t + H) - y_p (y* extrapolated to second order), i.e. on the error the new command can
still change.  With exact F_hat this is a Smith predictor built from the ultra-local model.

Command filter (not in the paper; ``filter_s`` per axis in the gains file, 0 = off): the law's u
goes through a first-order low-pass u_f += dt / (T_f + dt) (u - u_f) before allocation.  F_hat
stays consistent because it is built from the command that really went out (u_applied, after the
filter, allocation and saturation): the filter is part of the loop, not hidden from it.  It keeps
the measurement noise that F_hat (an estimated second derivative) carries from reaching the
thrusters as PWM chatter (docs/control.md).

Practice points (DESIGN.md): F_hat uses the command that really reached the plant in the previous
tick (after allocation and saturation: u_applied), never a low-passed y; y, y_dot, y_ddot come
from the sliding-window least-squares estimator (liva_fsw.core.estimator); the integral stops
integrating in the direction that pushes an axis further into saturation (the allocator reports
per-axis saturation, the controller decides).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from liva_fsw.core.config import ConfigError, Section, data_path, load_toml, toml_text
from liva_fsw.core.constants import DOF_NAMES, KINDS, SCENARIOS
from liva_fsw.core.kinematics import wrap_angle

MODE_PID, MODE_IPID, MODE_2DOF = 0, 1, 2
GAIN_KEYS = ("K_P", "K_I", "K_D", "alpha", "beta", "a", "filter_s", "predict_s")
# row index of each quantity in the (8, 6) gains array used by the kernels
ROW = {k: i for i, k in enumerate(GAIN_KEYS)}
ROW_MODE = len(GAIN_KEYS)
G_ROWS = ROW_MODE + 1
G_KP, G_KI, G_KD = ROW["K_P"], ROW["K_I"], ROW["K_D"]
G_ALPHA, G_BETA, G_A = ROW["alpha"], ROW["beta"], ROW["a"]
G_FILTER = ROW["filter_s"]
G_PREDICT = ROW["predict_s"]
# rows of the controller state array ``cstate`` (CS_ROWS, 6) used by the kernels
CS_INT_E = 0         # int(e) dt
CS_U_APPLIED = 1     # u applied (previous tick, feedback part; what F_hat's history holds)
CS_U = 2             # u demanded (previous tick, after the command filter; the anti-windup looks at its sign)
CS_ROWS = 3
# sane ranges, enforced on load and on every set-gains command
GAIN_LIMITS = {"K_P": (0.0, 1e3), "K_I": (0.0, 1e3), "K_D": (0.0, 1e3),
               "alpha": (-10.0, 10.0), "beta": (-10.0, 10.0), "a": (1e-3, 1e5), "filter_s": (0.0, 2.0),
               "predict_s": (0.0, 1.0)}


def modes_for(kind: str) -> np.ndarray:
    if kind == "pid":
        return np.full(6, MODE_PID)
    if kind == "ipid":
        return np.full(6, MODE_IPID)
    if kind == "2dof":
        return np.full(6, MODE_2DOF)
    if kind == "hybrid":
        return np.array([MODE_2DOF] * 3 + [MODE_IPID] * 3)     # eq. (30)-(31) on x, y, z; eq. (32) on angles
    raise ValueError(f"unknown controller {kind!r}; one of {', '.join(KINDS)}")


@dataclass
class Gains:
    """Gains of one controller kind, plus the estimator and observer settings that go with them."""

    kind: str
    G: np.ndarray                       # (8, 6): K_P, K_I, K_D, alpha, beta, a, filter_s, mode
    window_position_s: float = 0.05
    window_attitude_s: float = 0.05
    use_current_feedforward: bool = False
    integral_limit: float = 1.0         # |K_I int(e)| is bounded by this (units of u)
    source: str = ""
    meta: dict = field(default_factory=dict)

    def get(self, axis: str, key: str) -> float:
        return float(self.G[ROW[key], DOF_NAMES.index(axis)])

    def set(self, axis: str, **values: float) -> None:
        """Validated update; raises ValueError naming the bad key/value (nothing changes then)."""
        if axis not in DOF_NAMES:
            raise ValueError(f"unknown axis {axis!r}; one of {', '.join(DOF_NAMES)}")
        new = self.G.copy()
        for k, v in values.items():
            if k not in GAIN_LIMITS:
                raise ValueError(f"unknown gain {k!r}; one of {', '.join(GAIN_KEYS)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"gain {axis}.{k} must be a finite number, got {v!r}")
            lo, hi = GAIN_LIMITS[k]
            if not lo <= v <= hi:
                raise ValueError(f"gain {axis}.{k} = {v!r} outside [{lo:g}, {hi:g}]")
            new[ROW[k], DOF_NAMES.index(axis)] = float(v)
        self.G[:] = new

    def as_dict(self) -> dict:
        return {ax: {k: self.get(ax, k) for k in GAIN_KEYS} for ax in DOF_NAMES}

    def to_toml(self) -> str:
        """The gains file (read by :func:`load_gains`), numbers to 6 significant digits."""
        def g6(v: float) -> float:
            return float(f"{v:.6g}")
        doc: dict = {"controller": self.kind}
        if self.source:
            doc["source"] = self.source
        doc["estimator"] = {"window_position_s": g6(self.window_position_s),
                            "window_attitude_s": g6(self.window_attitude_s)}
        doc["observer"] = {"use_current_feedforward": bool(self.use_current_feedforward)}
        doc["integrator"] = {"limit": g6(self.integral_limit)}
        doc["axis"] = {ax: {k: g6(self.get(ax, k)) for k in GAIN_KEYS} for ax in DOF_NAMES}
        return toml_text(doc)


def gains_path(kind: str, scenario: str = "tracking") -> Path:
    """The shipped gains of a controller for a scenario (tuned with ``liva-fsw tune``).

    Gains come per scenario because the estimator window must follow the measurement noise
    (none in §4.1, +-0.1 m / +-2.3 deg in §4.2)."""
    return data_path("gains", scenario, f"{kind}.toml")


def gains_scenario(scenario: str) -> str:
    """The scenario whose shipped gains fly ``scenario``: itself for the paper's scenarios
    (:data:`~liva_fsw.core.constants.SCENARIOS`), ``tracking`` for any other scenario file."""
    return scenario if scenario in SCENARIOS else "tracking"


def load_gains(kind: str, path: str | Path | None = None, scenario: str = "tracking") -> Gains:
    """Load the gains file of a controller kind (default: the shipped one for ``scenario``)."""
    if kind not in KINDS:
        raise ValueError(f"unknown controller {kind!r}; one of {', '.join(KINDS)}")
    if path is None and not gains_path(kind, scenario).exists():
        raise ValueError(f"no shipped gains for scenario {scenario!r}; give a gains file")
    path = Path(path) if path is not None else gains_path(kind, scenario)
    doc = Section(load_toml(path), path)
    file_kind = doc.string("controller", kind, choices=KINDS)
    if file_kind != kind:
        raise ConfigError(path, "controller", file_kind, f'"{kind}" (this file is for another controller)')
    G = np.zeros((G_ROWS, 6))
    G[ROW_MODE] = modes_for(kind)
    axes = doc.sub("axis")
    for j, ax in enumerate(DOF_NAMES):
        sec = axes.sub(ax)
        for k in GAIN_KEYS:
            lo, hi = GAIN_LIMITS[k]
            default = 0.0 if k in ("alpha", "beta", "filter_s", "predict_s") else (1.0 if k == "a" else None)
            if default is None:
                G[ROW[k], j] = sec.number(k, lo=lo, hi=hi)
            else:
                G[ROW[k], j] = sec.number(k, default, lo=lo, hi=hi)
    est = doc.sub("estimator", {})
    obs = doc.sub("observer", {})
    integ = doc.sub("integrator", {})
    g = Gains(kind, G,
              est.number("window_position_s", 0.05, lo=1e-3, hi=2.0),
              est.number("window_attitude_s", 0.05, lo=1e-3, hi=2.0),
              obs.boolean("use_current_feedforward", False),
              integ.number("limit", 1.0, lo=0.0, hi=100.0),
              doc.string("source", ""))
    doc.finish()              # a misspelt gain is an error, never silently the default
    return g


@njit(cache=True)
def control_law(dt, y, yd, ydd, wdd, ref, G, cstate, sat, int_limit, u_out, Fhat_out, e_out,
                u_fc=None, h_fc=0.0):
    """Six SISO laws (eq. 26-33).  ``wdd`` is the applied command seen through the estimator's
    window (liva_fsw.core.estimator, "matched estimate of F").  ``cstate`` rows ``CS_*``: int(e),
    u_applied (previous tick, feedback part), u demanded (previous tick).  Writes u, F_hat, e.

    ``u_fc`` (N, 6), ``h_fc``: the applied command forecast at t + (j + 1/2) h_fc from the
    commands already sent (liva_fsw.core.thrust_response.tr_forecast); with them an i-PID axis
    whose ``predict_s`` = H > 0 closes its feedback on the state predicted H ahead (the
    module docstring, "Dead-time predictor")."""
    for i in range(6):
        Kp = G[G_KP, i]
        Ki = G[G_KI, i]
        Kd = G[G_KD, i]
        alpha = G[G_ALPHA, i]
        beta = G[G_BETA, i]
        a = G[G_A, i]
        mode = int(G[ROW_MODE, i])       # hybrid: 2-DOF on x, y, z (eq. 30-31), i-PID on angles (eq. 32)
        H = G[G_PREDICT, i]
        if H > 0.0 and mode >= 1 and u_fc is not None and h_fc > 0.0:
            # the ultra-local model (25) run H ahead: y_ddot = F_hat + a u_applied(s), with F_hat
            # held and u_applied(s) the thrust already on its way (a Smith predictor, model-free)
            Fp = ydd[i] - a * wdd[i]
            yp = y[i]
            ydp = yd[i]
            s = 0.0
            for j in range(u_fc.shape[0]):
                st = min(h_fc, H - s)
                if st <= 0.0:
                    break
                acc = Fp + a * u_fc[j, i]
                yp += ydp * st + 0.5 * acc * st * st
                ydp += acc * st
                s += st
            e = ref[0, i] + ref[1, i] * s + 0.5 * ref[2, i] * s * s - yp
            ed = ref[1, i] + ref[2, i] * s - ydp
        else:
            e = ref[0, i] - y[i]         # e = y* - y (sign note in the module docstring)
            ed = ref[1, i] - yd[i]
        if i >= 3:
            e = wrap_angle(e)
        # anti-windup: do not integrate further into a saturated direction
        if not (sat[i] > 0.5 and e * cstate[CS_U, i] > 0.0):
            cstate[CS_INT_E, i] += e * dt
        if Ki > 0.0:
            lim = int_limit / Ki
            if cstate[CS_INT_E, i] > lim:
                cstate[CS_INT_E, i] = lim
            elif cstate[CS_INT_E, i] < -lim:
                cstate[CS_INT_E, i] = -lim
        u = Kp * e + Ki * cstate[CS_INT_E, i] + Kd * ed      # PID: the feedback terms of eq. (27)
        Fh = 0.0
        if mode >= 1:
            Fh = ydd[i] - a * wdd[i]                        # eq. (26), ultra-local model eq. (25) with h = 2
            u += (-Fh + ref[2, i]) / a                      # eq. (27); eq. (32) on the hybrid's angles
            if mode == 2:
                # + the PD feed-forward G of eq. (28) / (30) (sign note above): u of eq. (29) / (31)
                u += alpha * Kp * ref[0, i] + beta * Kd * ref[1, i]
        Tf = G[G_FILTER, i]
        if Tf > 0.0:                                        # the command filter (module docstring)
            u = cstate[CS_U, i] + dt / (Tf + dt) * (u - cstate[CS_U, i])
        u_out[i] = u                                        # U = [u_x .. u_psi], eq. (33)
        Fhat_out[i] = Fh
        e_out[i] = e
