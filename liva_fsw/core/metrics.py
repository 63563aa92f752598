"""The paper's performance indexes (eq. 34-37), computed exactly as written down here.

For a run sampled at t_k = k dt (k = 0..N-1), e_real = eta - r (eq. 34's "real tracking error",
from the TRUE state, not the measurement), and u_i[k] the control input of thruster i:

    IAE_j  = sum_k |e_real,j[k]| dt                 (eq. 34, rectangle rule; per axis j)
    ITAE_j = sum_k t_k |e_real,j[k]| dt             (eq. 35)
    ISCI   = sum_i sum_k u_i[k]^2 dt                (eq. 36)
    IVCI   = sum_i sum_k |u_i[k] - u_i[k-1]|        (eq. 37, total variation, k >= 1)

Units.  u_i is the thruster command normalised by its coefficient, u_i = F_T,i / K_T,i
(dimensionless, |u_i| <= 1 at the 40 N limit).  The paper prints "sum u_i (N)" as the unit of
both columns but its ISCI values (about 2 for 100 s of tracking) only fit a normalised command
integrated over time, so that is what we compute; eq. 36 as printed has no dt, which we add so
the figure does not depend on the sample rate.  IVCI has no dt (it is a sum of increments) and so
does depend on the rate: it is computed at the control rate (1 kHz).  Angles are wrapped before
taking |e| (a 2 pi error is no error).

PWM chatter (not in the paper; every result reports it beside the effort, because a controller
that switches its thrusters rail to rail costs nothing in an ideal plant and burns motors and
batteries on a real one).  For the PWM samples p_i[k] each thruster i received at t_k, held until
t_{k+1} (what an ESC does with a PWM value):

    TV_i        = sum_k |p_i[k] - p_i[k-1]| / (t_last - t_first)       [us/s]  total variation per second
    at_limit_i  = sum_k [p_i[k] <= pwm_min + tol or p_i[k] >= pwm_max - tol] (t_{k+1} - t_k) / (t_last - t_first)

``pwm_chatter`` takes samples and their times (any spacing: a daemon's ticks jitter, an ESC path
holds values), so the simulator, the flight-log reader and a running accumulator all call the same
function; ``pwm_chatter_sums`` gives the additive parts for a chunk so an accumulator can add
chunks (``prev_pwm_us`` / ``prev_t`` carry the last sample of the previous chunk).
"""
from __future__ import annotations

import numpy as np

from liva_fsw.core.constants import DOF_NAMES
from liva_fsw.core.angles import wrap_pi   # (no numba: log tools stay quick to start)


def tracking_error(eta: np.ndarray, ref: np.ndarray) -> np.ndarray:
    e = np.asarray(eta, float) - np.asarray(ref, float)       # e_real of eq. (34)
    e[:, 3:] = wrap_pi(e[:, 3:])
    return e


def iae(t: np.ndarray, e: np.ndarray) -> np.ndarray:
    dt = _dt(t)
    return np.sum(np.abs(e), axis=0) * dt                      # IAE, eq. (34)


def itae(t: np.ndarray, e: np.ndarray) -> np.ndarray:
    dt = _dt(t)
    return np.sum(np.asarray(t)[:, None] * np.abs(e), axis=0) * dt     # ITAE, eq. (35)


def isci(t: np.ndarray, u: np.ndarray) -> float:
    return float(np.sum(np.asarray(u) ** 2) * _dt(t))          # ISCI, eq. (36) (with dt, see above)


def ivci(u: np.ndarray) -> float:
    return float(np.sum(np.abs(np.diff(np.asarray(u), axis=0))))     # IVCI, eq. (37)


def _dt(t) -> float:
    t = np.asarray(t, float)
    if len(t) < 2:
        raise ValueError("need at least two samples")
    d = np.diff(t)
    dt = float(np.median(d))
    if dt <= 0 or np.max(np.abs(d - dt)) > 1e-6 * max(1.0, dt) + 1e-9:
        raise ValueError("samples must be evenly spaced in time")
    return dt


def paper_metrics(t, eta, ref, u_thruster) -> dict:
    """{'iae': {axis: v}, 'itae': {axis: v}, 'isci': v, 'ivci': v}"""
    e = tracking_error(eta, ref)
    a, b = iae(t, e), itae(t, e)
    return {"iae": dict(zip(DOF_NAMES, map(float, a))), "itae": dict(zip(DOF_NAMES, map(float, b))),
            "isci": isci(t, u_thruster), "ivci": ivci(u_thruster)}


#: A PWM within this of a limit counts as "at the limit" (the clamps put it exactly there).
PWM_LIMIT_TOL_US = 0.5


def pwm_chatter_sums(t, pwm_us, pwm_min_us, pwm_max_us, *, prev_t=None, prev_pwm_us=None,
                     tol_us: float = PWM_LIMIT_TOL_US) -> tuple[np.ndarray, np.ndarray, float]:
    """The additive parts of the chatter figure for one chunk of samples: (sum of |dp| per
    thruster [us], time at a limit per thruster [s], duration [s]).  With ``prev_t`` /
    ``prev_pwm_us`` (the last sample of the previous chunk) the chunk's first increment and the
    previous sample's holding time are included, so summing the chunks of a flight gives the
    figure of the whole flight.  Non-finite samples are refused (ValueError)."""
    t = np.asarray(t, float).reshape(-1)
    p = np.asarray(pwm_us, float)
    if p.ndim == 1:
        p = p[:, None]
    if p.shape[0] != t.shape[0]:
        raise ValueError(f"pwm_us has {p.shape[0]} samples, t has {t.shape[0]}")
    lo = np.broadcast_to(np.asarray(pwm_min_us, float), (p.shape[1],))
    hi = np.broadcast_to(np.asarray(pwm_max_us, float), (p.shape[1],))
    if prev_t is not None:
        t = np.concatenate([[float(prev_t)], t])
        p = np.vstack([np.asarray(prev_pwm_us, float).reshape(1, -1), p])
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
        raise ValueError("pwm_chatter: non-finite time or PWM sample")
    if len(t) < 2:
        return np.zeros(p.shape[1]), np.zeros(p.shape[1]), 0.0
    dt = np.diff(t)
    if np.any(dt < 0):
        raise ValueError("pwm_chatter: sample times must not decrease")
    tv = np.sum(np.abs(np.diff(p, axis=0)), axis=0)
    at = (p[:-1] <= lo + tol_us) | (p[:-1] >= hi - tol_us)          # held from t_k to t_{k+1}
    return tv, np.sum(at * dt[:, None], axis=0), float(t[-1] - t[0])


def pwm_chatter(t, pwm_us, pwm_min_us, pwm_max_us, names=None, *, tol_us: float = PWM_LIMIT_TOL_US) -> dict:
    """PWM chatter of one run: per thruster the total variation of PWM per second [us/s] and the
    share of the time spent at a PWM limit, plus the mean and the largest over the thrusters.

    ``t`` (n,) sample times [s]; ``pwm_us`` (n, n_thr) what each thruster received; the limits
    scalars or per thruster.  Returns ``{"tv_us_per_s": {name: v}, "at_limit_share": {name: v},
    "tv_us_per_s_mean", "tv_us_per_s_max", "at_limit_share_mean", "at_limit_share_max",
    "full_swings_per_s"}`` where ``full_swings_per_s`` is the mean TV in units of the PWM range
    (1 = one rail-to-rail swing per second and thruster)."""
    tv, at, dur = pwm_chatter_sums(t, pwm_us, pwm_min_us, pwm_max_us, tol_us=tol_us)
    n = tv.shape[0]
    names = list(names) if names is not None else [f"T{i + 1}" for i in range(n)]
    if len(names) != n:
        raise ValueError(f"{len(names)} names for {n} thrusters")
    if dur <= 0:
        raise ValueError("pwm_chatter: need at least two samples spanning a positive time")
    rate = tv / dur
    share = at / dur
    span = float(np.mean(np.broadcast_to(np.asarray(pwm_max_us, float) - np.asarray(pwm_min_us, float), (n,))))
    return {"tv_us_per_s": dict(zip(names, map(float, rate))),
            "at_limit_share": dict(zip(names, map(float, share))),
            "tv_us_per_s_mean": float(np.mean(rate)), "tv_us_per_s_max": float(np.max(rate)),
            "at_limit_share_mean": float(np.mean(share)), "at_limit_share_max": float(np.max(share)),
            "full_swings_per_s": float(np.mean(rate) / span) if span > 0 else float("nan")}


def wire_samples(t, pwm_us, esc_every: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The PWM samples that went on the wire when only every ``esc_every``-th tick's command is
    sent (the simulator's ESC slots, k % esc_every == 0): (times, pwm) of those ticks.  Each value
    is held until the next slot, which is what :func:`pwm_chatter` assumes."""
    k = max(1, int(esc_every))
    return np.asarray(t)[::k], np.asarray(pwm_us)[::k]
