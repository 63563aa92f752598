"""Thrust allocation (paper §2.5-2.6, eq. 19-24).

    F_T = P^-1 K_T u          (21)        -F_maxb <= F_T <= F_maxf     (22)
    tau_c = P F_T = K_T u     (23)

The configuration matrix P has one column per thruster, P_i = [d_i; r_i x d_i] for a thruster at
r_i (body frame, relative to CO) pushing along the unit vector d_i; for T1 this is eq. 24.

Saturation.  Clipping each F_T,i on its own would silently turn the demanded wrench into one
with another direction.  Instead the allocator works through priority groups of axes (from the
vehicle file, highest first; PX4-style desaturation by stated priority), each with a share
c_g in [0, 1] of the thrusters' range it may move them by:

    F = 0
    for each group g:  F_g = P^-1 tau_g  (tau restricted to the axes of g)
                       s_g = the largest s in [0, 1] with  lo <= F + s F_g <= hi
                                                     and  |s F_g,i| <= c_g F_max,i
                       F  += s_g F_g

so inside each group the demanded wrench keeps its direction and is only shortened, a lower
group gets only the capacity the higher ones left (it never takes any from them), and no more of
it than its share.  When nothing saturates every s_g = 1 and F = P^-1 tau exactly, whatever the
order.  An axis whose group got s_g < 1 is reported as saturated (the controllers stop
integrating into it: anti-windup driven by the mixer's flag).

Weakly actuated axes.  The shipped vehicle allocates z, psi, x-y first and roll, then pitch,
last.  Pitch is held only through a +-4 mm couple of the horizontal thrusters (at most 0.45 N m
with all four at their limits, against a metacentric restoring moment of W z_g = 5.1 N m/rad), so
a pitch demand fills whatever the other axes leave, rail to rail; its share (vehicle.toml
``[allocation] share``) bounds what pitch may spend, and with share 0 pitch is left to the
restoring moment.

Lost capacity.  ``set_capacity(c)`` tells the allocator that thruster i can give only c_i of its
range (e.g. 0.25 for the worst-case scenario's T1): its limits shrink and the groups are
desaturated against them.  A thruster with c_i = 0 has failed: its column is removed and P^-1 is
replaced by the pseudo-inverse of the remaining 6x5 matrix (least squares over the axes, weighted
by priority), so no demand is ever sent to it.  When the fault is unknown to the allocator (as in
the paper's worst case) the plant simply delivers less than was asked on that thruster; the
model-free controllers see that as part of F_hat.

The kernel (:func:`allocate_kernel`) allocates nothing: the caller passes the output and a
scratch vector (the tick kernel's own scratch rows).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from liva_fsw.core.config import ConfigError, Section
from liva_fsw.core.constants import DOF_NAMES


def configuration_matrix(positions: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """P (6 x n): column i is [d_i; r_i x d_i] (eq. 24 for T1)."""
    n = positions.shape[0]
    P = np.zeros((6, n))
    for i in range(n):
        d = directions[i] / np.linalg.norm(directions[i])
        P[:3, i] = d                                 # P_i = [d_i; r_i x d_i], eq. (24) for T1
        P[3:, i] = np.cross(positions[i], d)
    return P


@dataclass
class Allocator:
    """Holds P, K_T, the limits and the priority groups, and recomputes P^-1 only on change."""

    P: np.ndarray
    K_T: np.ndarray
    F_maxf: np.ndarray
    F_maxb: np.ndarray
    groups: list[list[int]]
    capacity: np.ndarray = field(default=None)
    share: np.ndarray = field(default=None)      # per group: the share of the thrusters' range it may use

    def __post_init__(self):
        n = self.P.shape[1]
        if self.capacity is None:
            self.capacity = np.ones(n)
        if self.share is None:
            self.share = np.ones(len(self.groups))
        self.share = np.clip(np.asarray(self.share, dtype=float), 0.0, 1.0)
        if self.share.shape != (len(self.groups),):
            raise ValueError(f"share: one value per priority group ({len(self.groups)}), got {self.share.shape}")
        self._scratch = np.zeros(n)
        self.group_of_axis = np.full(6, -1, dtype=np.int64)
        for gi, g in enumerate(self.groups):
            for ax in g:
                self.group_of_axis[ax] = gi
        self._update()

    @classmethod
    def from_section(cls, doc: Section, P: np.ndarray) -> "Allocator":
        al = doc.sub("allocation")
        n = P.shape[1]
        K_T = al.vector("K_T", n, lo=1e-6, hi=1e4)           # K_T = diag[K_T1 .. K_T6], eq. (19)
        fmaxf = al.number("F_maxf_n", lo=0, lo_open=True, hi=1e4)   # eq. (22)
        fmaxb = al.number("F_maxb_n", lo=0, lo_open=True, hi=1e4)
        pr = al.raw("priority")
        groups: list[list[int]] = []
        seen: set[str] = set()
        if not isinstance(pr, list) or not all(isinstance(g, list) for g in pr):
            raise ConfigError(doc.file, "allocation.priority", pr, "an array of arrays of axis names")
        for gi, g in enumerate(pr):
            idx = []
            for name in g:
                if name not in DOF_NAMES or name in seen:
                    raise ConfigError(doc.file, f"allocation.priority[{gi}]", name,
                                      f"each of {', '.join(DOF_NAMES)} exactly once")
                seen.add(name)
                idx.append(DOF_NAMES.index(name))
            groups.append(idx)
        if seen != set(DOF_NAMES):
            raise ConfigError(doc.file, "allocation.priority", pr,
                              f"every axis once; missing {sorted(set(DOF_NAMES) - seen)}")
        share = np.ones(len(groups))
        if al.has("share"):
            share = al.vector("share", len(groups), lo=0.0, hi=1.0)   # one per group of `priority`
        if abs(np.linalg.det(P)) < 1e-12:
            raise ConfigError(doc.file, "thruster", "geometry", "a configuration matrix P that is invertible")
        return cls(P, K_T, np.full(n, fmaxf), np.full(n, fmaxb), groups, share=share)

    def _update(self) -> None:
        c = np.clip(np.asarray(self.capacity, dtype=float), 0.0, 1.0)
        self.lo = -self.F_maxb * c                   # -F_maxb <= F_T <= F_maxf (eq. 22), times capacity
        self.hi = self.F_maxf * c
        # a group's share is of the healthy thruster's range (the larger of the two limits)
        self.span = np.maximum(self.F_maxb, self.F_maxf).astype(float)
        self.glim = np.outer(self.share, self.span)
        alive = c > 0.0
        if alive.all():
            self.Pinv = np.linalg.inv(self.P)        # P^-1 of eq. (21)
        else:
            # Weighted least squares over the axes with the remaining columns: higher-priority
            # groups weigh more, so what cannot be achieved falls on the lowest-priority axes.
            w = np.array([10.0 ** (len(self.groups) - self.group_of_axis[a]) for a in range(6)])
            Wsq = np.diag(np.sqrt(w))
            Pa = self.P[:, alive]
            Pinv = np.zeros((self.P.shape[1], 6))
            Pinv[alive, :] = np.linalg.pinv(Wsq @ Pa) @ Wsq
            self.Pinv = Pinv

    def set_capacity(self, capacity) -> None:
        """Per-thruster capacity in [0, 1] (1 = healthy, 0 = failed)."""
        cap = np.asarray(capacity, dtype=float)
        if cap.shape != self.capacity.shape or not np.all(np.isfinite(cap)):
            raise ValueError(f"capacity must be {self.capacity.shape[0]} finite numbers")
        self.capacity = np.clip(cap, 0.0, 1.0)
        self._update()

    def set_share(self, share) -> None:
        """Per priority group the share of the thrusters' range it may use (0 = none, 1 = all)."""
        sh = np.asarray(share, dtype=float)
        if sh.shape != self.share.shape or not np.all(np.isfinite(sh)):
            raise ValueError(f"share must be {self.share.shape[0]} finite numbers (one per priority group)")
        self.share[:] = np.clip(sh, 0.0, 1.0)
        self.glim[:, :] = np.outer(self.share, self.span)   # in place: the kernels' arrays see it

    def arrays(self) -> tuple:
        """(P, Pinv, lo, hi, group_of_axis, n_groups, group_limit) for the compiled kernels;
        ``group_limit`` (n_groups, n): how far group g may move thruster i (share_g x range_i)."""
        return (self.P, self.Pinv, self.lo, self.hi, self.group_of_axis, len(self.groups), self.glim)

    def allocate(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """tau (body wrench demand, 6) -> (F_T within limits, saturated flag per axis)."""
        F = np.zeros(self.P.shape[1])
        sat = np.zeros(6)
        allocate_kernel(np.asarray(tau, dtype=float), self.Pinv, self.lo, self.hi,
                        self.group_of_axis, len(self.groups), self.glim, F, sat, self._scratch)
        return F, sat.astype(bool)

    def wrench(self, F: np.ndarray) -> np.ndarray:
        """tau = P F_T (eq. 23)."""
        return self.P @ F


@njit(cache=True)
def allocate_kernel(tau, Pinv, lo, hi, group_of_axis, n_groups, group_limit, F_out, sat_out, Fg):
    """Prioritised, direction-keeping desaturation with a share per group (module docstring).
    Writes F_out, sat_out; ``Fg`` (n) is scratch.  No allocation."""
    n = Pinv.shape[0]
    for i in range(n):
        F_out[i] = 0.0
    for a in range(6):
        sat_out[a] = 0.0
    for g in range(n_groups):
        fmax = 0.0
        for i in range(n):
            acc = 0.0
            for a in range(6):
                if group_of_axis[a] == g:
                    acc += Pinv[i, a] * tau[a]
            Fg[i] = acc                              # F_g = P^-1 tau_g, eq. (21) (tau_g = K_T u on g's axes)
            if abs(acc) > fmax:
                fmax = abs(acc)
        if fmax == 0.0:
            continue
        tiny = 1e-12 + 1e-12 * fmax                  # rounding in P^-1 is not a demand on a thruster
        s = 1.0                                      # the largest s in [0, 1] inside eq. (22) and the share
        for i in range(n):
            f = Fg[i]
            if f > tiny:
                room = (hi[i] - F_out[i]) / f
                if room < s:
                    s = room
                room = group_limit[g, i] / f
                if room < s:
                    s = room
            elif f < -tiny:
                room = (lo[i] - F_out[i]) / f
                if room < s:
                    s = room
                room = -group_limit[g, i] / f
                if room < s:
                    s = room
        if s < 0.0:
            s = 0.0
        for i in range(n):
            F_out[i] += s * Fg[i]
            # numerical guard: never exceed limits by rounding
            if F_out[i] > hi[i]:
                F_out[i] = hi[i]
            elif F_out[i] < lo[i]:
                F_out[i] = lo[i]
        if s < 1.0 - 1e-9:
            for a in range(6):
                if group_of_axis[a] == g and tau[a] != 0.0:
                    sat_out[a] = 1.0
