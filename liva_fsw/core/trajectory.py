"""Reference trajectories r(t) with r_dot and r_ddot (paper §4.1, §4.2).

    r1 = [x_d, y_d, z_d, 0, 0, 0]:   x_d = 2 sin(0.096 t) + 2 sin(0.288 t)
                                     y_d = 2 sin(0.048 t) + 2 sin(0.144 t)
                                     z_d = -0.1 t
    r2 = r1 with psi_d = sin(0.016 pi t)

r1 and r2 climb 10 m in their 100 s; the shipped pool (liva_fsw/data/pool_map.toml) is 4 m deep,
and its down-looking camera (0.10 m below the body origin) works 1.0 to 3.0 m above the floor
markers (docs/camera.md), i.e. for a level vehicle at z in [-2.0, 0.0] m (floor at z = 1.1).  The
pool-sized versions keep the paper's x-y path and yaw and replace the ramp by one smooth climb
that stays inside that band with margin:

    r1-pool = r1 with z_d = Z_START - (Z_START - Z_END) (1 - cos(pi t / T_CLIMB)) / 2
    r2-pool = r2 with the same z_d

from z = -0.5 m (camera 1.5 m above the floor: the worst case's +0.3 m initial error still
leaves 1.2 m) to z = -1.7 m (2.7 m above the floor) over 100 s, starting and ending at rest
(climb rate at most 0.019 m/s).

Both are sums of sines plus a ramp, which is the form every reference here takes:
    r_i(t) = offset_i + rate_i t + sum_k A_ik sin(w_ik t + phase_ik)
so one compiled evaluator serves the simulator; ``hold`` is the constant case.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from liva_fsw.core.constants import REFERENCES

K_MAX = 2


@dataclass(frozen=True)
class SineSumReference:
    name: str
    A: np.ndarray       # (6, K)
    w: np.ndarray       # (6, K) rad/s
    phase: np.ndarray   # (6, K) rad
    offset: np.ndarray  # (6,)
    rate: np.ndarray    # (6,)

    def eval(self, t: float) -> np.ndarray:
        out = np.empty((3, 6))
        sine_sum_eval(float(t), self.A, self.w, self.phase, self.offset, self.rate, out)
        return out

    def arrays(self) -> tuple:
        return self.A, self.w, self.phase, self.offset, self.rate

    def shifted(self, offset) -> "SineSumReference":
        return SineSumReference(self.name, self.A, self.w, self.phase, self.offset + np.asarray(offset), self.rate)


@njit(cache=True)
def sine_sum_eval(t, A, w, ph, off, rate, out):
    """out[0] = r(t), out[1] = r_dot(t), out[2] = r_ddot(t)."""
    for i in range(6):
        r = off[i] + rate[i] * t
        rd = rate[i]
        rdd = 0.0
        for k in range(A.shape[1]):
            s = np.sin(w[i, k] * t + ph[i, k])
            c = np.cos(w[i, k] * t + ph[i, k])
            r += A[i, k] * s
            rd += A[i, k] * w[i, k] * c
            rdd -= A[i, k] * w[i, k] * w[i, k] * s
        out[0, i] = r
        out[1, i] = rd
        out[2, i] = rdd


def _base(name: str) -> SineSumReference:
    A = np.zeros((6, K_MAX))
    w = np.zeros((6, K_MAX))
    A[0] = [2.0, 2.0]
    w[0] = [0.096, 0.288]
    A[1] = [2.0, 2.0]
    w[1] = [0.048, 0.144]
    rate = np.zeros(6)
    rate[2] = -0.1
    return SineSumReference(name, A, w, np.zeros((6, K_MAX)), np.zeros(6), rate)


def r1() -> SineSumReference:
    """§4.1 tracking reference."""
    return _base("r1")


def r2() -> SineSumReference:
    """§4.2 worst-case reference: r1 plus psi_d = sin(0.016 pi t)."""
    ref = _base("r2")
    ref.A[5, 0] = 1.0
    ref.w[5, 0] = 0.016 * np.pi
    return ref


#: The pool-sized climb (see the module docstring): z from Z_START to Z_END [m, NED] over T_CLIMB [s].
POOL_Z_START_M = -0.5
POOL_Z_END_M = -1.7
POOL_CLIMB_S = 100.0


def _pool(ref: SineSumReference, name: str) -> SineSumReference:
    """``ref`` with its z ramp replaced by the pool-sized climb:
    z = (Z_START + Z_END)/2 + (Z_START - Z_END)/2 * sin(pi t / T + pi/2)."""
    A, w, ph = ref.A.copy(), ref.w.copy(), ref.phase.copy()
    off, rate = ref.offset.copy(), ref.rate.copy()
    half = (POOL_Z_START_M - POOL_Z_END_M) / 2.0
    A[2] = 0.0
    w[2] = 0.0
    ph[2] = 0.0
    A[2, 0] = half
    w[2, 0] = np.pi / POOL_CLIMB_S
    ph[2, 0] = np.pi / 2.0
    off[2] = (POOL_Z_START_M + POOL_Z_END_M) / 2.0
    rate[2] = 0.0
    return SineSumReference(name, A, w, ph, off, rate)


def r1_pool() -> SineSumReference:
    """r1 sized to the shipped pool: r1's x-y path, the pool climb in z (module docstring)."""
    return _pool(r1(), "r1-pool")


def r2_pool() -> SineSumReference:
    """r2 sized to the shipped pool: r2's x-y path and yaw, the pool climb in z."""
    return _pool(r2(), "r2-pool")


_REFS = {"r1": r1, "r2": r2, "r1-pool": r1_pool, "r2-pool": r2_pool}


def hold(eta) -> SineSumReference:
    """Hold a pose: r = eta, r_dot = r_ddot = 0."""
    z = np.zeros((6, K_MAX))
    return SineSumReference("hold", z, z.copy(), z.copy(), np.asarray(eta, dtype=float).copy(), np.zeros(6))


def reference(kind: str, **kw) -> SineSumReference:
    """``reference("r1")``, ``reference("r2")``, ``reference("r1-pool")``, ``reference("r2-pool")``,
    ``reference("hold", eta=[...])``."""
    if kind in _REFS:
        return _REFS[kind]()
    if kind == "hold":
        return hold(kw.get("eta", np.zeros(6)))
    raise ValueError(f"unknown reference {kind!r}; one of {', '.join(REFERENCES)}, hold")
