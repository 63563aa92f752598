"""What the thrusters are making now, from the commands sent to them: the model of the thrust
behind F_hat (eq. 26) once thrusters have dynamics.

The i-PID's estimate of the unmodelled dynamics, F_hat = y_ddot - a u_applied (eq. 26), is only
right if u_applied is the generalised force acting on the vehicle at that moment.  The paper's
thrusters follow the command at once, so "the command sent" and "the force acting" are the same.
A T200-class thruster does not: nothing for a dead time (~0.11 s from a new PWM), then a first
order spin-up (~0.12 s) or spin-down (~0.06 s), rate limited (liva_fsw/data/thruster_dynamics.toml).
An F_hat that takes the command for the force reads the missing thrust as a disturbance and fights
it: through a realistic actuation path the loop then rides the rails (docs/control.md).

So the command history behind F_hat carries, per thruster i, the calibration's model of the
thruster (the same one the simulated plant uses, liva_fsw.sim.plant, and ``liva-fsw calib
thrusters step`` fits):

    p_i(t)   = the thrust command sent at t - T_i           T_i = dead time + board latency
    F_i      -> p_i first order over each interval d:  F_i = p_i + (F_i - p_i) exp(-d / tau)
                tau = tau_up,i while |F_i| grows toward p_i (same sign), tau_down,i otherwise
                (a reversal: tau_down down to zero, then tau_up)
    |dF_i|  <= S_i d                                        (slew limit)

advanced exactly between the switching times t_e + T_i of the delayed command (a command is
piecewise constant between sends; the slew limit is applied per interval, exact while it does
not bind, and the daemon advances every tick), and mapped to eta coordinates the way a sent command is
(u = J^-T (P F - tau_ff) / K_T, liva_fsw.core.pipeline).  With ``on = 0`` (no dynamics: the
paper's scenarios) nothing here runs and the history holds the command as sent.

State (arrays, updated in place, nothing allocated per call):
    tr_x (n, TR_COLS)   per thruster: T_i, tau_up, tau_down, S_i, F_i now, p_i now, model time
    tr_t (M,)           send times of the last M commands (a ring)
    tr_f (M, n)         their thrust commands [N]
    tr_meta (2 + n,)    int64: [on, commands pushed, next command to take per thruster ...]
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

TR_DEAD, TR_TAU_UP, TR_TAU_DOWN, TR_SLEW, TR_F, TR_TARGET, TR_T = range(7)
TR_COLS = 7
RING = 2048          # commands kept: a 1 s dead time (the file's limit) at a 1 kHz send rate fits


def new_thrust_response(n: int, ring: int = RING) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The state of a thrust model that is off (the command is the force): (tr_x, tr_t, tr_f,
    tr_meta)."""
    tr_x = np.zeros((n, TR_COLS))
    tr_x[:, TR_SLEW] = np.inf
    tr_x[:, TR_T] = np.nan
    return tr_x, np.zeros(ring), np.zeros((ring, n)), np.zeros(2 + n, dtype=np.int64)


def configure_thrust_response(tr_x: np.ndarray, tr_meta: np.ndarray, dynamics, latency_s: float = 0.0) -> None:
    """Switch the model on with one ``ThrusterDynamics`` per thruster (liva_fsw.core.thruster) and
    the board path's latency (added to each dead time), or off with ``dynamics=None``.  In place;
    the model restarts from zero thrust."""
    n = tr_x.shape[0]
    if dynamics is None:
        tr_meta[0] = 0
        tr_x[:, :TR_F] = 0.0
        tr_x[:, TR_SLEW] = np.inf
    else:
        dyns = tuple(dynamics)
        if len(dyns) != n or any(d is None for d in dyns):
            raise ValueError(f"thrust model: one ThrusterDynamics per thruster ({n}), got {len(dyns)}")
        if not (math.isfinite(latency_s) and 0.0 <= latency_s <= 1.0):
            raise ValueError(f"thrust model: board latency must be in [0, 1] s, got {latency_s!r}")
        for i, d in enumerate(dyns):
            tr_x[i, TR_DEAD] = d.dead_time_s + latency_s
            tr_x[i, TR_TAU_UP] = d.spin_up_time_constant_s
            tr_x[i, TR_TAU_DOWN] = d.spin_down_time_constant_s
            tr_x[i, TR_SLEW] = d.slew_limit_n_per_s
        tr_meta[0] = 1
    tr_reset(tr_x, tr_meta)


@njit(cache=True)
def tr_reset(tr_x, tr_meta):
    """Forget the commands: zero thrust, no model time yet (the next advance starts there)."""
    for i in range(tr_x.shape[0]):
        tr_x[i, TR_F] = 0.0
        tr_x[i, TR_TARGET] = 0.0
        tr_x[i, TR_T] = np.nan
        tr_meta[2 + i] = 0
    tr_meta[1] = 0


@njit(cache=True)
def first_order_thrust(f, p, d, tau_up, tau_down, slew):
    """The thrust after an interval d from f toward the command's thrust p: spin-down (tau_down)
    while |f| falls, through zero, then spin-up (tau_up) while it grows, each exactly; the change
    bounded by slew * d (exact while the slew limit does not bind, which takes a step above
    slew * tau: 30 N with the defaults)."""
    if d <= 0.0:
        return f
    f0 = f
    if not (abs(p) > abs(f) and p * f >= 0.0):          # spinning down, or through zero
        if tau_down <= 0.0:
            f = 0.0 if p * f0 < 0.0 else p
            rest = d if p * f0 < 0.0 else 0.0
        elif p * f < 0.0:                                # the demand reversed: down to zero first
            s0 = tau_down * math.log((f - p) / (-p))     # f + (f - p)(e^(-s/tau) - 1) = 0
            if s0 >= d:
                f = p + (f - p) * math.exp(-d / tau_down)
                rest = 0.0
            else:
                f = 0.0
                rest = d - s0
        else:
            f = p + (f - p) * math.exp(-d / tau_down)
            rest = 0.0
    else:
        rest = d
    if rest > 0.0:                                       # spinning up
        f = p if tau_up <= 0.0 else p + (f - p) * math.exp(-rest / tau_up)
    lim = slew * d
    if f - f0 > lim:
        f = f0 + lim
    elif f0 - f > lim:
        f = f0 - lim
    return f


@njit(cache=True, inline="always")
def _first_order(tr_x, i, d):
    """Thruster i's thrust over an interval d toward its (delayed) command."""
    if d > 0.0:
        tr_x[i, TR_F] = first_order_thrust(tr_x[i, TR_F], tr_x[i, TR_TARGET], d, tr_x[i, TR_TAU_UP],
                                           tr_x[i, TR_TAU_DOWN], tr_x[i, TR_SLEW])


@njit(cache=True)
def tr_push(tr_t, tr_f, tr_meta, t, thrust_n):
    """The thrust command ``thrust_n`` was sent at t.  A second command at the same t replaces the
    first (the daemon may send twice in a tick: a command, then neutral)."""
    M = tr_t.shape[0]
    cnt = tr_meta[1]
    if cnt > 0:
        row = (cnt - 1) % M
        if t < tr_t[row]:
            return                                      # older than the newest command: ignored
        if t == tr_t[row]:
            taken = False
            for i in range(thrust_n.shape[0]):
                if tr_meta[2 + i] >= cnt:
                    taken = True
            if not taken:                               # not yet in effect: replace it
                for i in range(thrust_n.shape[0]):
                    tr_f[row, i] = thrust_n[i]
                return
    row = cnt % M
    tr_t[row] = t
    for i in range(thrust_n.shape[0]):
        tr_f[row, i] = thrust_n[i]
    tr_meta[1] = cnt + 1


@njit(cache=True)
def tr_advance(tr_x, tr_t, tr_f, tr_meta, t):
    """Advance every thruster's modelled thrust to time t (a time before the model's is a no-op)."""
    M = tr_t.shape[0]
    cnt = tr_meta[1]
    for i in range(tr_x.shape[0]):
        T = tr_x[i, TR_T]
        if T != T:                                      # first call: the model starts here
            T = t
        if t < T:
            continue
        k = tr_meta[2 + i]
        if cnt - k > M:                                 # overrun: the oldest commands are gone
            k = cnt - M
        dead = tr_x[i, TR_DEAD]
        while k < cnt:
            row = k % M
            ts = tr_t[row] + dead                       # when this command starts to act
            if ts > t:
                break
            if ts > T:
                _first_order(tr_x, i, ts - T)
                T = ts
            tr_x[i, TR_TARGET] = tr_f[row, i]
            k += 1
        _first_order(tr_x, i, t - T)
        tr_x[i, TR_T] = t
        tr_meta[2 + i] = k


@njit(cache=True)
def tr_forecast(tr_x, tr_t, tr_f, tr_meta, t, h, out):
    """The thrust each thruster will make at t + (j + 1/2) h, j = 0 .. out.shape[0] - 1, from the
    commands already sent (none after them: the forecast of what the next command cannot change
    before its dead time), into ``out`` (N, n).  The state is not changed; call after
    :func:`tr_advance` to t."""
    M = tr_t.shape[0]
    cnt = tr_meta[1]
    N = out.shape[0]
    for i in range(tr_x.shape[0]):
        f = tr_x[i, TR_F]
        p = tr_x[i, TR_TARGET]
        T = tr_x[i, TR_T]
        if T != T:
            T = t
        k = tr_meta[2 + i]
        if cnt - k > M:
            k = cnt - M
        dead = tr_x[i, TR_DEAD]
        tau_up = tr_x[i, TR_TAU_UP]
        tau_dn = tr_x[i, TR_TAU_DOWN]
        slew = tr_x[i, TR_SLEW]
        for j in range(N):
            tj = t + (j + 0.5) * h
            while True:
                ts = tj
                nxt = False
                if k < cnt:
                    tsw = tr_t[k % M] + dead
                    if tsw <= tj:
                        ts = tsw
                        nxt = True
                d = ts - T
                if d > 0.0:
                    f = first_order_thrust(f, p, d, tau_up, tau_dn, slew)
                    T = ts
                if not nxt:
                    break
                p = tr_f[k % M, i]
                k += 1
            out[j, i] = f
