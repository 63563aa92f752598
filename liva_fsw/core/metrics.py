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
