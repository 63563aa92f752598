"""The paper's metrics (eq. 34-37) accumulated tick by tick while the mission flies.

:func:`liva_fsw.core.metrics.paper_metrics` computes them from whole arrays; this computes the same
sums incrementally on the loop thread, one compiled call per mission tick (about a microsecond), so
that the daemon knows a flight's metrics the moment the mission ends whatever its length and
whether or not a log is written (``liva-fsw run --sim --json --no-log``), and exits without reading
anything back.

Rectangle rule as in core/metrics.py: sample k weighs the time until the next sample (the nominal
period for the last one), so on the fast clock, where ticks are exactly one period apart, the sums
equal ``paper_metrics`` over the same ticks; on a real-time clock a skipped deadline makes the
previous sample cover the gap, as the log's resampling onto the control-rate grid does.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from liva_fsw.core.constants import DOF_NAMES

# layout of the accumulator array
A_IAE = 0        # 6: sum |e| w      (the previous sample's |e| is weighed once its interval is known)
A_ITAE = 6       # 6: sum t |e| w
A_ISCI = 12      # sum u^2 w
A_IVCI = 13      # sum |u_k - u_k-1|
A_T0 = 14        # mission time of the first sample
A_TPREV = 15     # mission time of the previous sample
A_N = 16         # samples
A_EPREV = 17     # 6: |e| of the previous sample
A_USQ = 23       # sum u^2 of the previous sample
A_UPREV = 24     # 6: u of the previous sample (thrusters)
A_LEN = 30


@njit(cache=True)
def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def accumulate(acc, t, eta, r, thrust_n, inv_kt):
    """One mission sample at mission time ``t``: e = eta - r (angles wrapped), u = thrust_n * inv_kt."""
    n = acc[A_N]
    if n > 0:
        w = t - acc[A_TPREV]
        tp = acc[A_TPREV] - acc[A_T0]
        for j in range(6):
            acc[A_IAE + j] += acc[A_EPREV + j] * w
            acc[A_ITAE + j] += tp * acc[A_EPREV + j] * w
        acc[A_ISCI] += acc[A_USQ] * w
    else:
        acc[A_T0] = t
    usq = 0.0
    for i in range(thrust_n.shape[0]):
        u = thrust_n[i] * inv_kt[i]
        usq += u * u
        if n > 0:
            acc[A_IVCI] += abs(u - acc[A_UPREV + i])
        acc[A_UPREV + i] = u
    for j in range(6):
        e = eta[j] - r[j]
        if j >= 3:
            e = _wrap(e)
        acc[A_EPREV + j] = abs(e)
    acc[A_USQ] = usq
    acc[A_TPREV] = t
    acc[A_N] = n + 1.0


class MissionMetrics:
    """The metrics of one mission, accumulated.  ``add(t, eta, r, thrust_n)`` per mission tick
    (compiled, no allocation); :meth:`result` any time (the partial sums so far)."""

    def __init__(self, mission: int, K_T: np.ndarray, rate_hz: float, *, truth: bool):
        self.mission = int(mission)
        self.period = 1.0 / float(rate_hz)
        self.rate_hz = float(rate_hz)
        self.inv_kt = 1.0 / np.asarray(K_T, float)
        self.truth = bool(truth)
        self.acc = np.zeros(A_LEN)
        self.final = False
        self.complete = False

    def add(self, t: float, eta: np.ndarray, r: np.ndarray, thrust_n: np.ndarray) -> None:
        accumulate(self.acc, t, eta, r, thrust_n, self.inv_kt)

    @property
    def ticks(self) -> int:
        return int(self.acc[A_N])

    def end(self, complete: bool) -> None:
        self.final = True
        self.complete = bool(complete)

    def sums(self) -> np.ndarray:
        """[iae(6), itae(6), isci, ivci, t_last, mission_s]: the last sample weighs one period."""
        a = self.acc
        out = np.zeros(16)
        if a[A_N] == 0:
            return out
        w = self.period
        tp = a[A_TPREV] - a[A_T0]
        out[0:6] = a[A_IAE:A_IAE + 6] + a[A_EPREV:A_EPREV + 6] * w
        out[6:12] = a[A_ITAE:A_ITAE + 6] + tp * a[A_EPREV:A_EPREV + 6] * w
        out[12] = a[A_ISCI] + a[A_USQ] * w
        out[13] = a[A_IVCI]
        out[14] = a[A_TPREV]
        out[15] = tp + w
        return out

    def result(self) -> dict:
        s = self.sums()
        return {"mission": self.mission, "iae": dict(zip(DOF_NAMES, map(float, s[0:6]))),
                "itae": dict(zip(DOF_NAMES, map(float, s[6:12]))), "isci": float(s[12]), "ivci": float(s[13]),
                "mission_s": float(s[15]), "ticks": self.ticks, "rate_hz": self.rate_hz,
                "error_source": "true state (simulated backend)" if self.truth else "estimate eta_hat (no truth)",
                "final": self.final, "complete": self.complete}
