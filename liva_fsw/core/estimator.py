"""Derivative estimation from noisy, time-stamped measurements.

The model-free laws need y, y_dot and y_ddot (F_hat = y_ddot - a u, eq. 26) from position fixes
(+-0.1 m noise) and attitude (+-2.3 deg).  Finite differences amplify that noise by 1/dt^2 (at
1 kHz a 0.03 m error becomes 6e4 m/s^2).  We use the algebraic / sliding-window least-squares
estimator of the model-free-control literature (Mboup, Join & Fliess 2009): over the samples of
the last T seconds, fit

    y(t_j) ~ c0 + c1 s_j + c2 s_j^2,      s_j = (t_j - t_newest) / T  in [-1, 0]

by least squares **with the samples' own time stamps** (so jitter and missing samples are taken
into account, and samples of different sensors arrive at their own rates), and evaluate the fitted
polynomial and its derivatives at the control instant t (which may be later than the newest
sample: the latency of a camera fix is then extrapolated over, not ignored).  The discrete
least-squares weights are exact for any quadratic -- the property the continuous algebraic
formula only gets from an exact-enough quadrature (Simpson, not trapezoid).  The window length
trades noise against lag; it is per sensor group, set in the gains file.

Matched estimate of F (eq. 26).  F_hat = y_ddot - a u needs the command u *as seen through the
same window*: the estimate of y_ddot is a kernel-weighted average of y_ddot over the window, so
comparing it with the instantaneous u would mix a lagged acceleration with a current command
(with a 50 ms window the i-PID loop then chatters or goes unstable unless a is made very large).
The algebraic estimators integrate u with the same kernel.  We get that exactly by keeping, per
axis, W(t) = double integral of the applied command (piecewise constant between control ticks),
storing W(t_j) beside every sample y(t_j), and fitting the same quadratic to W: its second
derivative W_ddot_hat is u averaged with exactly the kernel that y_ddot_hat sees, and

    F_hat = y_ddot_hat - a W_ddot_hat.

A least-squares quadratic's second derivative ignores any affine trend, so W may be offset by
a + b t at will (``w_rebase``) to keep its size bounded on long runs.

State lives in plain arrays (for the compiled kernels): ``tb[g, k]`` time stamps, ``yb[g, k, :]``
samples, ``meta[g] = (head, count)`` for group g = 0 (position x, y, z) and 1 (attitude
phi, theta, psi).  Attitude samples are unwrapped on entry so psi does not jump at +-pi.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from liva_fsw.core.kinematics import wrap_angle

NMAX = 1024   # samples kept per group (>= window x rate)
# rows of the command history wh[k] (per control tick k): W_k, its rate V_k, u applied from t_k
WH_W, WH_V, WH_U = 0, 1, 2


def new_state(nmax: int = NMAX) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tb, yb, meta); yb[g, k, 0:3] holds y, yb[g, k, 3:6] holds W at the same instant."""
    return np.zeros((2, nmax)), np.zeros((2, nmax, 6)), np.zeros((2, 2), dtype=np.int64)


def new_w_history(nmax: int = NMAX) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(wt, wh, wmeta): per control tick k the time t_k and rows W_k, V_k, u_k (u applied from t_k)."""
    return np.zeros(nmax), np.zeros((nmax, 3, 6)), np.zeros(2, dtype=np.int64)


@njit(cache=True)
def w_at(wt, wh, wmeta, t, out):
    """W(t) for the 6 axes from the tick history (exact for a command held between ticks)."""
    nmax = wt.shape[0]
    head = wmeta[0]
    count = wmeta[1]
    if count == 0:
        for i in range(6):
            out[i] = 0.0
        return
    idx = (head - 1) % nmax
    k = 0
    while k < count - 1 and wt[idx] > t:
        idx = (idx - 1) % nmax
        k += 1
    d = t - wt[idx]
    for i in range(6):
        out[i] = wh[idx, WH_W, i] + wh[idx, WH_V, i] * d + 0.5 * wh[idx, WH_U, i] * d * d


@njit(cache=True)
def w_record(wt, wh, wmeta, t, u_applied):
    """Close the interval since the previous tick and record tick t with the command applied from t."""
    nmax = wt.shape[0]
    head = wmeta[0]
    count = wmeta[1]
    if count == 0:
        for i in range(6):
            wh[head, WH_W, i] = 0.0
            wh[head, WH_V, i] = 0.0
            wh[head, WH_U, i] = u_applied[i]
    else:
        prev = (head - 1) % nmax
        d = t - wt[prev]
        if d < 0.0:
            d = 0.0
        for i in range(6):
            W = wh[prev, WH_W, i] + wh[prev, WH_V, i] * d + 0.5 * wh[prev, WH_U, i] * d * d
            V = wh[prev, WH_V, i] + wh[prev, WH_U, i] * d
            wh[head, WH_W, i] = W
            wh[head, WH_V, i] = V
            wh[head, WH_U, i] = u_applied[i]
    wt[head] = t
    wmeta[0] = (head + 1) % nmax
    if count < nmax:
        wmeta[1] = count + 1


@njit(cache=True)
def w_rebase(wt, wh, wmeta, tb, yb, meta, es, limit):
    """If |W| exceeds limit, subtract the affine function W_n + V_n (t - t_n) of the newest tick
    from every stored W (ticks and samples); estimates are unchanged (module docstring)."""
    nmax = wt.shape[0]
    if wmeta[1] == 0:
        return
    newest = (wmeta[0] - 1) % nmax
    big = False
    for i in range(6):
        if abs(wh[newest, WH_W, i]) > limit or abs(wh[newest, WH_V, i]) > limit:
            big = True
    if not big:
        return
    tn = wt[newest]
    W0 = wh[newest, WH_W].copy()
    V0 = wh[newest, WH_V].copy()
    for k in range(wmeta[1]):
        idx = (newest - k) % nmax
        for i in range(6):
            wh[idx, WH_W, i] -= W0[i] + V0[i] * (wt[idx] - tn)
            wh[idx, WH_V, i] -= V0[i]
    for g in range(2):
        nm = tb.shape[1]
        for k in range(meta[g, 1]):
            idx = (meta[g, 0] - 1 - k) % nm
            for i in range(3):
                j = 3 * g + i
                yb[g, idx, 3 + i] -= W0[j] + V0[j] * (tb[g, idx] - tn)
        es[g, _ES_N] = -1.0          # stored W changed: sums are recomputed on next use


ES_SIZE = 25        # es[g]: t0, S_0..S_4, Y_{k,c} (k = 0..2, c = 0..5), n in window
_ES_N = 24


def new_sums() -> np.ndarray:
    """Running least-squares sums per group (see ``est_push``); -1 in the last slot = stale."""
    es = np.zeros((2, ES_SIZE))
    es[:, _ES_N] = -1.0
    return es


@njit(cache=True)
def est_reset(meta, es):
    meta[:, :] = 0
    es[:, :] = 0.0
    es[:, _ES_N] = -1.0


@njit(cache=True, inline="always")
def _acc(es, g, tau, yrow, sign):
    p = 1.0
    for m in range(5):
        es[g, 1 + m] += sign * p
        p *= tau
    p = 1.0
    for k in range(3):
        for c in range(6):
            es[g, 6 + 6 * k + c] += sign * yrow[c] * p
        p *= tau


@njit(cache=True)
def _recompute(tb, yb, meta, es, g, window):
    """Sums from scratch, centred on the newest sample (also the periodic re-centring)."""
    nmax = tb.shape[1]
    count = meta[g, 1]
    for j in range(ES_SIZE):
        es[g, j] = 0.0
    if count == 0:
        es[g, _ES_N] = -1.0
        return
    newest = (meta[g, 0] - 1) % nmax
    tn = tb[g, newest]
    es[g, 0] = tn
    n = 0
    for k in range(count):
        idx = (newest - k) % nmax
        if tn - tb[g, idx] > window and n >= 3:
            break
        _acc(es, g, tb[g, idx] - tn, yb[g, idx], 1.0)
        n += 1
    es[g, _ES_N] = n


@njit(cache=True)
def est_push(tb, yb, meta, es, g, t, y, w, window):
    """Append a sample (t, y[3]) to group g with W(t) of its axes (w[3]); angles (g = 1) are
    unwrapped against the last one.  The window's least-squares sums are updated in O(1): the
    new sample is added, samples older than ``window`` are subtracted, and once per window the
    sums are recomputed around the newest sample (bounded round-off, small |t - t0|)."""
    nmax = tb.shape[1]
    head = meta[g, 0]
    count = meta[g, 1]
    if count > 0:
        last = (head - 1) % nmax
        if t <= tb[g, last]:
            return False          # not newer than the newest sample: refuse (time stamps rule)
    stale = es[g, _ES_N] < 0 or count == 0 or t - es[g, 0] > window
    n = int(es[g, _ES_N])
    if not stale and count == nmax and n >= count:
        # the ring is about to overwrite a sample that is still in the sums
        _acc(es, g, tb[g, head] - es[g, 0], yb[g, head], -1.0)
        n -= 1
    for i in range(3):
        v = y[i]
        if g == 1 and count > 0:
            prev = yb[g, (head - 1) % nmax, i]
            d = v - prev
            d = wrap_angle(d)
            v = prev + d
        yb[g, head, i] = v
        yb[g, head, 3 + i] = w[i]
    tb[g, head] = t
    meta[g, 0] = (head + 1) % nmax
    if count < nmax:
        meta[g, 1] = count + 1
    if stale:
        _recompute(tb, yb, meta, es, g, window)
        return True
    _acc(es, g, t - es[g, 0], yb[g, head], 1.0)
    n += 1
    newest = head
    while n > 3:
        oldest = (newest - (n - 1)) % nmax
        if t - tb[g, oldest] > window:
            _acc(es, g, tb[g, oldest] - es[g, 0], yb[g, oldest], -1.0)
            n -= 1
        else:
            break
    es[g, _ES_N] = n
    return True


@njit(cache=True)
def est_eval(tb, yb, meta, es, g, t_eval, window, out_y, out_yd, out_ydd, out_wdd):
    """Least-squares quadratic over the last ``window`` seconds of group g, evaluated at t_eval.

    Writes y, y_dot, y_ddot and W_ddot (3 each).  Returns the number of samples used (0: no data).
    The sums kept by ``est_push`` (about t0) are shifted to the newest sample and scaled by the
    window (s = (t_j - t_newest)/T) before the 3x3 normal equations are solved.
    """
    nmax = tb.shape[1]
    head = meta[g, 0]
    count = meta[g, 1]
    if count == 0:
        return 0
    if es[g, _ES_N] < 0:
        _recompute(tb, yb, meta, es, g, window)
    newest = (head - 1) % nmax
    tn = tb[g, newest]
    n = int(es[g, _ES_N])
    T = window
    d = tn - es[g, 0]
    md = -d
    # binomial shift: sum (tau - d)^k = sum_m C(k, m) S_m (-d)^(k - m)
    S0r = es[g, 1]
    S1r = es[g, 2] + md * es[g, 1]
    S2r = es[g, 3] + 2 * md * es[g, 2] + md * md * es[g, 1]
    S3r = es[g, 4] + 3 * md * es[g, 3] + 3 * md * md * es[g, 2] + md ** 3 * es[g, 1]
    S4r = (es[g, 5] + 4 * md * es[g, 4] + 6 * md * md * es[g, 3] + 4 * md ** 3 * es[g, 2]
           + md ** 4 * es[g, 1])
    se = (t_eval - tn) / T
    if n >= 3:
        A = np.empty((3, 3))
        A[0, 0] = S0r
        A[0, 1] = S1r / T
        A[0, 2] = S2r / T ** 2
        A[1, 0] = A[0, 1]
        A[1, 1] = A[0, 2]
        A[1, 2] = S3r / T ** 3
        A[2, 0] = A[0, 2]
        A[2, 1] = A[1, 2]
        A[2, 2] = S4r / T ** 4
        # the determinant only gates the solve (cofactors: no LU, no allocation); the inverse is
        # LAPACK's, as always (the same digits)
        det = (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]) - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
               + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))
        if abs(det) > 1e-15:
            Ainv = np.linalg.inv(A)
            for i in range(6):
                Y0 = es[g, 6 + i]
                Y1 = (es[g, 12 + i] + md * Y0) / T
                Y2 = (es[g, 18 + i] + 2 * md * es[g, 12 + i] + md * md * Y0) / T ** 2
                c0 = Ainv[0, 0] * Y0 + Ainv[0, 1] * Y1 + Ainv[0, 2] * Y2
                c1 = Ainv[1, 0] * Y0 + Ainv[1, 1] * Y1 + Ainv[1, 2] * Y2
                c2 = Ainv[2, 0] * Y0 + Ainv[2, 1] * Y1 + Ainv[2, 2] * Y2
                if i < 3:
                    out_y[i] = c0 + c1 * se + c2 * se * se
                    out_yd[i] = (c1 + 2.0 * c2 * se) / T
                    out_ydd[i] = 2.0 * c2 / T / T
                else:
                    out_wdd[i - 3] = 2.0 * c2 / T / T      # W_ddot_hat: u as F_hat (eq. 26) must see it
            return n
    # too few (or degenerate) samples: hold the newest value, no derivatives
    for i in range(3):
        out_y[i] = yb[g, newest, i]
        out_yd[i] = 0.0
        out_ydd[i] = 0.0
        out_wdd[i] = 0.0
    return n


class DerivativeEstimator:
    """Python face of the estimator (tests, tools); the kernels use the functions directly."""

    def __init__(self, window_position_s: float, window_attitude_s: float, nmax: int = NMAX):
        self.tb, self.yb, self.meta = new_state(nmax)
        self.es = new_sums()
        self.window = np.array([window_position_s, window_attitude_s])

    def push(self, group: int, t: float, y, w=None) -> bool:
        w = np.zeros(3) if w is None else np.asarray(w, dtype=float)
        return bool(est_push(self.tb, self.yb, self.meta, self.es, group, float(t),
                             np.asarray(y, dtype=float), w, float(self.window[group])))

    def estimate(self, group: int, t: float):
        y, yd, ydd, wdd = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
        n = est_eval(self.tb, self.yb, self.meta, self.es, group, float(t), float(self.window[group]),
                     y, yd, ydd, wdd)
        return y, yd, ydd, n
