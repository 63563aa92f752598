"""One control tick, from measurements to PWM (DESIGN.md "Data flow"):

    samples -> estimator (eta_hat, eta_dot_hat, eta_ddot_hat) -> current observer (eq. 15-17)
            -> six SISO laws (eq. 26-33) -> tau_eta = K_T u -> body wrench J^T tau_eta
            -> allocation with prioritised desaturation (eq. 21-22) -> F_T -> thruster map -> PWM

``tick_kernel`` is the compiled tick; the simulator calls it in its loop and
:class:`ControlPipeline` calls it from Python (the daemon, the tests).  It is pure computation:
arrays in, arrays out, no clock, no I/O.

Frames: the SISO loops act on eta (NED position, Euler angles).  Their output is a generalised
force in eta coordinates, tau_eta = K_T u, turned into the body wrench the thrusters must make by
tau_b = J(eta)^T tau_eta (power-consistent; the paper is silent on this, and without it a yawed
vehicle would push x demand along the wrong axis).  The command that reached the plant, for
F_hat (eq. 26), is mapped back the same way: u_applied = J^-T (P F_T - tau_ff) / K_T (tau_ff: the
current feed-forward, when on), with F_T the thrust that went out: ``record_applied_kernel``
reads the PWM on the wire back through the calibration table, in the daemon and in the simulator
alike.  The allocator's per-axis saturation flags are in body axes and are used for the eta axes
of the same index (the two coincide up to the attitude, which stays small here).

Kernel state.  The kernels take their state as named tuples of arrays (numba compiles them as
structs): :class:`EstimatorState`, :class:`ControllerState`,
:class:`ObserverState`, :class:`Allocation` and the thruster map
(:class:`~liva_fsw.core.thruster.ThrusterGrid`).  Arrays are updated in place; the scalars are
rebuilt per call.  Read a field once per call, not inside a loop: each read of a namedtuple field
costs a reference count (about 1 us per simulator step when run_chunk read them in its loops).
The output array's rows are named by ``OUT_ROWS`` and addressed only through the ``R_*``
constants below (module-level ints are compile-time constants in numba).  From Python,
numba types a namedtuple argument in Python (about 0.3 us per field and call) but a plain tuple in
C, so :class:`ControlPipeline` hands the state over as plain tuples to ``_tick_t``, ``_push_t``
and ``_record_applied_t``, which rebuild the named tuples inside compiled code.  The daemon's
step (``_step_a``) takes even fewer: the state lives in two arrays, the "arena", that the named
tuples' arrays are views of (see ``_arena_build``).
"""
from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from liva_fsw.core.allocation import allocate_kernel
from liva_fsw.core.controllers import CS_ROWS, CS_U, CS_U_APPLIED, G_PREDICT, ROW_MODE, Gains, control_law
from liva_fsw.core.estimator import (WH_U, est_eval, est_push, est_reset, new_state, new_sums, new_w_history,
                                     w_at, w_rebase, w_record)
from liva_fsw.core.kinematics import body_to_eta_force_t, eta_to_body_force_t, nu_from_eta_dot_t
from liva_fsw.core.constants import DOF_NAMES
from liva_fsw.core.observer import current_feedforward_t, observer_gains, observer_step
from liva_fsw.core.thrust_response import (TR_F, configure_thrust_response, new_thrust_response, tr_advance,
                                          tr_forecast, tr_push)
from liva_fsw.core.thruster import ThrusterGrid, grid_force_to_pwm, grid_pwm_to_force

# -- the kernel state ------------------------------------------------------------------------
EstimatorState = namedtuple("EstimatorState", "tb yb meta es wt wh wmeta win tr_x tr_t tr_f tr_meta")
EstimatorState.__doc__ = """The derivative estimator (liva_fsw.core.estimator): samples ``tb``,
``yb``, ``meta`` and running sums ``es`` per sensor group, the command history ``wt``, ``wh``,
``wmeta`` behind the matched F_hat (eq. 26), the window per group ``win`` = [position,
attitude] s, and the model of the thrust the commands make (``tr_*``,
liva_fsw.core.thrust_response: off unless the thrusters have dynamics), whose output is what that
history holds when it is on."""

ControllerState = namedtuple("ControllerState", "G cstate int_limit use_ff")
ControllerState.__doc__ = """The six SISO laws (liva_fsw.core.controllers): gains ``G`` (8, 6),
state ``cstate`` (rows ``CS_*``), the integral bound ``int_limit`` (units of u) and whether the
observer's current feed-forward is added (``use_ff``)."""

ObserverState = namedtuple("ObserverState", "obs K1 K2 vp")
ObserverState.__doc__ = """The current observer (eq. 15-17): ``obs`` rows ``OBS_*``, gains K_1, K_2
and the vehicle's parameter tuple ``vp`` (RigidBodyParams.pack)."""

Allocation = namedtuple("Allocation", "P Pinv lo hi group_of_axis n_groups group_limit K_T")
Allocation.__doc__ = """Thrust allocation (eq. 19-24): the configuration matrix P, its (pseudo-)
inverse, per-thruster limits, priority groups and what each group may move each thruster by
(Allocator.arrays) and K_T (eq. 19)."""

# rows of ObserverState.obs
OBS_ROWS = ("nu_hat", "nu_c_hat", "tau_c")
OBS_NU_HAT = OBS_ROWS.index("nu_hat")          # nu_hat (eq. 15)
OBS_NU_C_HAT = OBS_ROWS.index("nu_c_hat")      # nu_c_hat, body frame (eq. 16)
OBS_TAU_C = OBS_ROWS.index("tau_c")            # tau_c applied in the last tick (body wrench)

# rows of the kernel's output array
OUT_ROWS = ("eta_hat", "eta_dot_hat", "eta_ddot_hat", "e", "F_hat", "u", "tau_c", "thrust_n",
            "pwm_us", "saturated", "u_thruster", "tau_applied", "nu_c_hat", "tau_ff")
R = {k: i for i, k in enumerate(OUT_ROWS)}
R_ETA_HAT = R["eta_hat"]
R_ETA_DOT_HAT = R["eta_dot_hat"]
R_ETA_DDOT_HAT = R["eta_ddot_hat"]
R_E = R["e"]
R_F_HAT = R["F_hat"]
R_U = R["u"]
R_TAU_C = R["tau_c"]                # body wrench demanded (J^T K_T u, plus tau_ff)
R_THRUST_N = R["thrust_n"]          # F_T allocated, N
R_PWM_US = R["pwm_us"]
R_SATURATED = R["saturated"]        # per axis, 1.0 / 0.0
R_U_THRUSTER = R["u_thruster"]      # F_T / K_T per thruster (the metrics' u_i)
R_TAU_APPLIED = R["tau_applied"]    # P F_T
R_NU_C_HAT = R["nu_c_hat"]
R_TAU_FF = R["tau_ff"]              # the current feed-forward wrench (0 when off)


def new_estimator(window_position_s: float, window_attitude_s: float, n_thrusters: int = 6) -> EstimatorState:
    tb, yb, meta = new_state()
    wt, wh, wmeta = new_w_history()
    return EstimatorState(tb, yb, meta, new_sums(), wt, wh, wmeta,
                          np.array([window_position_s, window_attitude_s], dtype=float),
                          *new_thrust_response(n_thrusters))


@njit(cache=True)
def push_sample_kernel(est, g, t, y, w6):
    """Append the sample y (3) of sensor group g (0 position, 1 attitude) stamped t, with W(t) of
    its axes from the command history (``w6``: scratch of 6).  False if refused (not newer)."""
    w_at(est.wt, est.wh, est.wmeta, t, w6)
    return est_push(est.tb, est.yb, est.meta, est.es, g, t, y, w6[3 * g:3 * g + 3], est.win[g])


@njit(cache=True)
def _neutral(out, thr):
    for i in range(out.shape[1]):
        out[R_PWM_US, i] = thr.pwm_neutral_us
        out[R_THRUST_N, i] = 0.0


# rows of the tick kernel's scratch (one allocation per tick instead of one per small vector)
_W_Y, _W_YD, _W_YDD, _W_WDD, _W_U, _W_FH, _W_E, _W_TAU, _W_SAT, _W_F, _W_FG = range(11)
_W_OBS = 11                                       # 3 rows: the observer's new state
_W_CS = _W_OBS + len(OBS_ROWS)                    # CS_ROWS rows: the controller's new state
_W_FC = _W_CS + CS_ROWS                            # N_FC rows: the thrust forecast (dead-time predictor)
N_FC = 12                                         # forecast points over the longest predict_s
_W_UFC = _W_FC + N_FC                             # N_FC rows: the same as applied commands u
_W_ROWS = _W_UFC + N_FC


@njit(cache=True, inline="always")
def _finite_row(a):
    for i in range(a.shape[0]):
        if not np.isfinite(a[i]):
            return False
    return True


@njit(cache=True)
def tick_kernel(t, dt, ref, est, ctl, obs, alloc, thr, out, hold=False):
    """One control tick at time t (see module docstring).  Returns False (and neutral PWM, no
    state change) when a sample, the reference or an intermediate value is not finite.

    ``est``, ``ctl``, ``obs``, ``alloc``: EstimatorState, ControllerState, ObserverState,
    Allocation; ``thr``: the calibration's ThrusterGrid; ``out``: (len(OUT_ROWS), 6).
    ``hold``: this tick's command is not (yet) sent to the thrusters; the command history used
    by F_hat keeps the previously applied one until ``record_applied_kernel`` says otherwise."""
    w = np.empty((_W_ROWS, 6))
    y = w[_W_Y]
    yd = w[_W_YD]
    ydd = w[_W_YDD]
    wdd = w[_W_WDD]
    tb, yb, meta, es, wt, wh, wmeta, win, tr_x, tr_t, tr_f, tr_meta = est   # once: a field read in a loop costs a refcount
    for g in range(2):
        s = slice(3 * g, 3 * g + 3)                     # group g's axes
        n = est_eval(tb, yb, meta, es, g, t, win[g], y[s], yd[s], ydd[s], wdd[s])
        if n == 0:
            for i in range(6):
                out[R_PWM_US, i] = thr.pwm_neutral_us
            return False
    ok = _finite_row(y) and _finite_row(yd) and _finite_row(ydd) and _finite_row(ref[0]) \
        and _finite_row(ref[1]) and _finite_row(ref[2]) and np.isfinite(dt) and dt > 0.0
    if not ok:
        _neutral(out, thr)
        return False
    nu_meas = nu_from_eta_dot_t(y, yd)
    # work on copies so a non-finite result leaves the states untouched
    obs_new = w[_W_OBS:_W_OBS + len(OBS_ROWS)]
    obs_new[:, :] = obs.obs
    cstate_new = w[_W_CS:_W_CS + CS_ROWS]
    cstate_new[:, :] = ctl.cstate
    observer_step(dt, y, nu_meas, obs_new[OBS_TAU_C], obs_new[OBS_NU_HAT], obs_new[OBS_NU_C_HAT],
                  obs.K1, obs.K2, obs.vp)                                  # eq. (15)-(17)
    u = w[_W_U]
    Fh = w[_W_FH]
    e = w[_W_E]
    K_T = alloc.K_T
    P = alloc.P
    G = ctl.G
    h_fc = 0.0
    ufc = w[_W_UFC:_W_UFC + N_FC]
    if tr_meta[0] != 0:
        Hmax = 0.0
        for i in range(6):
            if G[ROW_MODE, i] >= 1.0 and G[G_PREDICT, i] > Hmax:
                Hmax = G[G_PREDICT, i]
        if Hmax > 0.0:
            # the thrust already on its way over the next Hmax (controllers: dead-time predictor)
            h_fc = Hmax / N_FC
            fc = w[_W_FC:_W_FC + N_FC]
            tr_advance(tr_x, tr_t, tr_f, tr_meta, t)
            tr_forecast(tr_x, tr_t, tr_f, tr_meta, t, h_fc, fc)
            tfp = out[R_TAU_FF]
            tf0 = (tfp[0], tfp[1], tfp[2], tfp[3], tfp[4], tfp[5])
            for j in range(N_FC):
                _thrust_u(y, fc[j], P, K_T, tf0, ufc[j])
    control_law(dt, y, yd, ydd, wdd, ref, G, cstate_new, out[R_SATURATED], ctl.int_limit,
                u, Fh, e, ufc, h_fc)                                       # eq. (26)-(33)
    tau_eta = (K_T[0] * u[0], K_T[1] * u[1], K_T[2] * u[2], K_T[3] * u[3], K_T[4] * u[4], K_T[5] * u[5])  # K_T u, eq. (19), (23)
    tb6 = eta_to_body_force_t(y, tau_eta)
    tau_b = w[_W_TAU]
    if ctl.use_ff:
        tau_ff = current_feedforward_t(nu_meas, obs_new[OBS_NU_C_HAT], obs.vp)
        for i in range(6):
            tau_b[i] = tb6[i] + tau_ff[i]
    else:
        tau_ff = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        for i in range(6):
            tau_b[i] = tb6[i]
    if not (_finite_row(tau_b) and _finite_row(obs_new[0]) and _finite_row(obs_new[1])
            and _finite_row(obs_new[2])):
        _neutral(out, thr)
        return False
    nthr = P.shape[1]                                # 6: P is square (eq. 21), the scratch rows fit
    F = w[_W_F]
    sat = w[_W_SAT]
    allocate_kernel(tau_b, alloc.Pinv, alloc.lo, alloc.hi, alloc.group_of_axis, alloc.n_groups,
                    alloc.group_limit, F, sat, w[_W_FG])                   # eq. (21)-(22)
    # tau_c = P F_T, eq. (23); u_applied for F_hat, eq. (26)
    ta = _mv_rows(P, F)
    ua = body_to_eta_force_t(y, (ta[0] - tau_ff[0], ta[1] - tau_ff[1], ta[2] - tau_ff[2],
                                 ta[3] - tau_ff[3], ta[4] - tau_ff[4], ta[5] - tau_ff[5]))
    # commit the new state
    obs.obs[:, :] = obs_new
    cstate = ctl.cstate
    cstate[:, :] = cstate_new
    for i in range(6):
        obs.obs[OBS_TAU_C, i] = ta[i]
        cstate[CS_U_APPLIED, i] = ua[i] / K_T[i]
        cstate[CS_U, i] = u[i]
    if tr_meta[0] != 0:
        # thrusters with dynamics: the history holds the thrust the model says acts now
        if not hold:
            tr_push(tr_t, tr_f, tr_meta, t, F)                             # sent now
        tr_advance(tr_x, tr_t, tr_f, tr_meta, t)
        um = w[_W_FG]
        _thrust_u(y, tr_x[:, TR_F], P, K_T, tau_ff, um)
        w_record(wt, wh, wmeta, t, um)
    elif hold and wmeta[1] > 0:
        w_record(wt, wh, wmeta, t, wh[(wmeta[0] - 1) % wt.shape[0], WH_U])   # (reads the previous row, writes the next)
    else:
        w_record(wt, wh, wmeta, t, cstate[CS_U_APPLIED])
    w_rebase(wt, wh, wmeta, tb, yb, meta, es, 1e6)
    grid_force_to_pwm(thr, F, out[R_PWM_US])                               # the thruster map (Figure 4)
    nu_c_hat = obs.obs[OBS_NU_C_HAT]
    for i in range(nthr):
        out[R_THRUST_N, i] = F[i]
        out[R_U_THRUSTER, i] = F[i] / K_T[i]
    for i in range(6):
        out[R_ETA_HAT, i] = y[i]
        out[R_ETA_DOT_HAT, i] = yd[i]
        out[R_ETA_DDOT_HAT, i] = ydd[i]
        out[R_E, i] = e[i]
        out[R_F_HAT, i] = Fh[i]
        out[R_U, i] = u[i]
        out[R_TAU_C, i] = tau_b[i]
        out[R_SATURATED, i] = sat[i]
        out[R_TAU_APPLIED, i] = ta[i]
        out[R_NU_C_HAT, i] = nu_c_hat[i]
        out[R_TAU_FF, i] = tau_ff[i]
    return True


@njit(cache=True, inline="always")
def _mv_rows(P, F):
    """P F for the (6, n) configuration matrix, as a 6-tuple (``mv``'s order)."""
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    a4 = 0.0
    a5 = 0.0
    for j in range(P.shape[1]):
        f = F[j]
        a0 += P[0, j] * f
        a1 += P[1, j] * f
        a2 += P[2, j] * f
        a3 += P[3, j] * f
        a4 += P[4, j] * f
        a5 += P[5, j] * f
    return (a0, a1, a2, a3, a4, a5)


@njit(cache=True, inline="always")
def _thrust_u(eta, F, P, K_T, tau_ff, u_out):
    """u = J^-T (P F - tau_ff) / K_T of the thrust F (the model's, ``tr_x[:, TR_F]``), into u_out."""
    ta = _mv_rows(P, F)
    ua = body_to_eta_force_t(eta, (ta[0] - tau_ff[0], ta[1] - tau_ff[1], ta[2] - tau_ff[2], ta[3] - tau_ff[3],
                                   ta[4] - tau_ff[4], ta[5] - tau_ff[5]))
    for i in range(6):
        u_out[i] = ua[i] / K_T[i]


@njit(cache=True)
def record_applied_kernel(t, thrust_n, est, ctl, alloc, out):
    """The thrust that really went out at time t (the PWM on the wire read back through the
    calibration table) becomes the applied command of the tick at t: u_applied = J^-T (P F_T -
    tau_ff) / K_T, held by the command history behind F_hat (eq. 26) until the next record.
    Must follow that tick (``out`` holds its eta_hat and tau_ff).  Returns False, changing
    nothing, when no tick was recorded at t or a value is not finite.

    With the thrust model on (thrusters with dynamics), the thrust becomes a command the model
    takes in, and the history holds the model's thrust at t (which a dead time leaves unchanged)."""
    return _record_core(t, thrust_n, est.wt, est.wh, est.wmeta, est.tr_x, est.tr_t, est.tr_f, est.tr_meta,
                        ctl.cstate, alloc.P, alloc.K_T, out)


@njit(cache=True, inline="always")
def _record_core(t, thrust_n, wt, wh, wmeta, tr_x, tr_t, tr_f, tr_meta, cstate, P, K_T, out):
    """:func:`record_applied_kernel` on the arrays it touches."""
    nmax = wt.shape[0]
    if wmeta[1] == 0:
        return False
    newest = (wmeta[0] - 1) % nmax
    if abs(wt[newest] - t) > 1e-9:
        return False
    for i in range(thrust_n.shape[0]):
        if not np.isfinite(thrust_n[i]):
            return False
    if tr_meta[0] != 0:
        tr_push(tr_t, tr_f, tr_meta, t, thrust_n)
        tr_advance(tr_x, tr_t, tr_f, tr_meta, t)
        tff = out[R_TAU_FF]
        um = cstate[CS_U_APPLIED]
        _thrust_u(out[R_ETA_HAT], tr_x[:, TR_F], P, K_T, (tff[0], tff[1], tff[2], tff[3], tff[4], tff[5]), um)
        for i in range(6):
            wh[newest, WH_U, i] = um[i]
        return True
    ta = _mv_rows(P, thrust_n)
    ua = body_to_eta_force_t(out[R_ETA_HAT], (ta[0] - out[R_TAU_FF, 0], ta[1] - out[R_TAU_FF, 1],
                                              ta[2] - out[R_TAU_FF, 2], ta[3] - out[R_TAU_FF, 3],
                                              ta[4] - out[R_TAU_FF, 4], ta[5] - out[R_TAU_FF, 5]))
    for i in range(6):
        if not np.isfinite(ua[i] / K_T[i]):
            return False
    for i in range(6):
        u = ua[i] / K_T[i]
        wh[newest, WH_U, i] = u
        cstate[CS_U_APPLIED, i] = u
    return True


# Python entry points (plain tuples in, named tuples rebuilt inside: see the module docstring)
@njit(cache=True)
def _push_t(est, g, t, y, w6):
    return push_sample_kernel(EstimatorState(*est), g, t, y, w6)


@njit(cache=True)
def _tick_t(t, dt, ref, est, ctl, obs, alloc, thr, out, hold):
    return tick_kernel(t, dt, ref, EstimatorState(*est), ControllerState(*ctl), ObserverState(*obs),
                       Allocation(*alloc), ThrusterGrid(*thr), out, hold)


@njit(cache=True)
def _record_applied_t(t, thrust_n, est, ctl, alloc, out):
    return record_applied_kernel(t, thrust_n, EstimatorState(*est), ControllerState(*ctl), Allocation(*alloc), out)


@njit(cache=True, inline="always")
def _push_finite(est, g, t, y, w6):
    if not (np.isfinite(t) and np.isfinite(y[0]) and np.isfinite(y[1]) and np.isfinite(y[2])):
        return False
    return push_sample_kernel(est, g, t, y, w6)


# -- the arena: the daemon's step with the state in two arrays ----------------------------------
# numba unboxes every array argument of a call from Python (about 0.15 us each on the development
# machine): the step's state as tuples of arrays would be 43 of them.  ControlPipeline keeps the state the step touches in one
# float64 and one int64 array instead (the "arena"), the named tuples' arrays being views into
# them, and _step_a rebuilds those views inside compiled code from the layout table at the head
# of the int arena (row k: offset, then up to three dimensions; a scalar is one float at its
# offset).  The rows, in order:
A_TB, A_YB, A_META, A_ES, A_WT, A_WH, A_WMETA, A_WIN, A_TR_X, A_TR_T, A_TR_F, A_TR_META = range(12)
A_OBS, A_K1, A_K2 = 12, 13, 14
A_VP = 15                     # 11 rows: vehicle.params.pack(), as _VP_KINDS says
A_THRUST_N, A_PWM, A_LENGTH, A_PWM_MIN, A_PWM_NEUTRAL, A_PWM_MAX = 26, 27, 28, 29, 30, 31
A_CSTATE, A_OUT, A_W6, A_REC_PWM, A_THRUST = 32, 33, 34, 35, 36
A_ROWS = 37
_VP_KINDS = ("f2", "f2", "f2", "f2", "f1", "f1", "s", "s", "f1", "f1", "s")


# (one view function per rank serves both arenas: numba compiles it for float64 and for int64)
@njit(cache=True, inline="always")
def _view1(F, L, k):
    o = L[k, 0]
    return F[o:o + L[k, 1]]


@njit(cache=True, inline="always")
def _view2(F, L, k):
    o, a, b = L[k, 0], L[k, 1], L[k, 2]
    return F[o:o + a * b].reshape((a, b))


@njit(cache=True, inline="always")
def _view3(F, L, k):
    o, a, b, c = L[k, 0], L[k, 1], L[k, 2], L[k, 3]
    return F[o:o + a * b * c].reshape((a, b, c))


@njit(cache=True)
def _step_a(t, dt, ref, F, I, G, int_limit, use_ff, alloc, hold, ta, ya, tp, yp, th, yh, rt):
    """The daemon's tick in one call, on the arena (``F``, ``I``; 14 arrays unboxed instead of
    43): first the applied PWM sent at ``rt`` that :meth:`ControlPipeline.defer_applied_pwm`
    held back (the arena's ``A_REC_PWM`` row; NaN: none), exactly what
    :func:`_record_applied_pwm_t` would have done right after the send (nothing touched the state
    in between); then push the new samples (attitude ``ya`` stamped ``ta``, position ``yp`` at
    ``tp``, then a held position ``yh`` at ``th``; a NaN stamp: none); then :func:`tick_kernel`."""
    L = I[:4 * A_ROWS].reshape((A_ROWS, 4))
    e = EstimatorState(_view2(F, L, A_TB), _view3(F, L, A_YB), _view2(I, L, A_META), _view2(F, L, A_ES),
                       _view1(F, L, A_WT), _view3(F, L, A_WH), _view1(I, L, A_WMETA), _view1(F, L, A_WIN),
                       _view2(F, L, A_TR_X), _view1(F, L, A_TR_T), _view2(F, L, A_TR_F), _view1(I, L, A_TR_META))
    vp = (_view2(F, L, A_VP), _view2(F, L, A_VP + 1), _view2(F, L, A_VP + 2), _view2(F, L, A_VP + 3),
          _view1(F, L, A_VP + 4), _view1(F, L, A_VP + 5), F[L[A_VP + 6, 0]], F[L[A_VP + 7, 0]],
          _view1(F, L, A_VP + 8), _view1(F, L, A_VP + 9), F[L[A_VP + 10, 0]])
    obs = ObserverState(_view2(F, L, A_OBS), _view2(F, L, A_K1), _view2(F, L, A_K2), vp)
    thr = ThrusterGrid(_view2(F, L, A_THRUST_N), _view2(F, L, A_PWM), _view1(I, L, A_LENGTH),
                       F[L[A_PWM_MIN, 0]], F[L[A_PWM_NEUTRAL, 0]], F[L[A_PWM_MAX, 0]])
    cstate = _view2(F, L, A_CSTATE)
    out = _view2(F, L, A_OUT)
    w6 = _view1(F, L, A_W6)
    a = Allocation(*alloc)
    if rt == rt:
        rpwm = _view1(F, L, A_REC_PWM)
        finite = True
        for i in range(rpwm.shape[0]):
            if not np.isfinite(rpwm[i]):
                finite = False
        if finite:
            thrust = _view1(F, L, A_THRUST)
            grid_pwm_to_force(thr, rpwm, thrust)
            _record_core(rt, thrust, e.wt, e.wh, e.wmeta, e.tr_x, e.tr_t, e.tr_f, e.tr_meta, cstate, a.P, a.K_T, out)
    if ta == ta:
        _push_finite(e, 1, ta, ya, w6)
    if tp == tp:
        _push_finite(e, 0, tp, yp, w6)
    if th == th:
        _push_finite(e, 0, th, yh, w6)
    return tick_kernel(t, dt, ref, e, ControllerState(G, cstate, int_limit, use_ff), obs, a, thr, out, hold)


def _arena_build(items):
    """``items``: (kind, value) in row order, kind "f1"/"f2"/"f3" (float64 arrays), "i1"/"i2"
    (int64 arrays) or "s" (a float).  Returns (F, I, views): the arenas with the values copied in
    (each array's offset a multiple of 8 elements: 64-byte rows) and, per item, its view in the
    arena (a float for "s")."""
    n_f = n_i = 0
    rows = []
    for kind, v in items:
        if kind == "s":
            rows.append((n_f, 0, 0, 0))
            n_f += 8
            continue
        a = np.asarray(v)
        want = np.float64 if kind[0] == "f" else np.int64
        if a.dtype != want or a.ndim != int(kind[1]):
            raise ValueError(f"arena: {kind} item with dtype {a.dtype} and shape {a.shape}")
        dims = tuple(a.shape) + (0,) * (3 - a.ndim)
        size = int(a.size)
        if kind[0] == "f":
            rows.append((n_f,) + dims)
            n_f += -(-size // 8) * 8
        else:
            rows.append((None,) + dims)           # int offsets after the layout table
            n_i += -(-size // 8) * 8
    head = -(-4 * len(rows) // 8) * 8
    F = np.zeros(max(n_f, 8))
    I = np.zeros(head + max(n_i, 8), dtype=np.int64)
    L = I[:4 * len(rows)].reshape((len(rows), 4))
    o_i = head
    views = []
    for k, ((kind, v), row) in enumerate(zip(items, rows)):
        if kind == "s":
            F[row[0]] = float(v)
            L[k] = row
            views.append(float(v))
            continue
        a = np.asarray(v)
        if kind[0] == "f":
            L[k] = row
            view = F[row[0]:row[0] + a.size].reshape(a.shape)
        else:
            L[k] = (o_i,) + row[1:]
            view = I[o_i:o_i + a.size].reshape(a.shape)
            o_i += -(-int(a.size) // 8) * 8
        view[...] = a
        views.append(view)
    return F, I, views


@njit(cache=True)
def _record_applied_pwm_t(t, pwm_us, thr, wt, wh, wmeta, tr_x, tr_t, tr_f, tr_meta, cstate, P, K_T, out, thrust):
    """:func:`record_applied_kernel` of the PWM that went out, read back through the calibration
    table (``grid_pwm_to_force``) in the same call; only the arrays it touches are passed (each
    argument costs the call from Python its unboxing)."""
    for i in range(pwm_us.shape[0]):
        if not np.isfinite(pwm_us[i]):
            return False
    grid_pwm_to_force(ThrusterGrid(*thr), pwm_us, thrust)
    return _record_core(t, thrust, wt, wh, wmeta, tr_x, tr_t, tr_f, tr_meta, cstate, P, K_T, out)


class TickOutput:
    """One tick's results: ``ok`` and the rows of the kernel's output (a private copy), by name.
    The rows are views made when asked for, so a tick that nobody reads in full costs one copy."""

    __slots__ = ("ok", "rows")

    def __init__(self, ok: bool, rows: np.ndarray):
        self.ok = ok
        self.rows = rows

    eta_hat = property(lambda self: self.rows[R_ETA_HAT])
    eta_dot_hat = property(lambda self: self.rows[R_ETA_DOT_HAT])
    e = property(lambda self: self.rows[R_E])
    F_hat = property(lambda self: self.rows[R_F_HAT])
    u = property(lambda self: self.rows[R_U])
    tau_c = property(lambda self: self.rows[R_TAU_C])
    thrust_n = property(lambda self: self.rows[R_THRUST_N])
    pwm_us = property(lambda self: self.rows[R_PWM_US])
    saturated = property(lambda self: self.rows[R_SATURATED] > 0.5)
    nu_c_hat = property(lambda self: self.rows[R_NU_C_HAT])

    def __repr__(self) -> str:
        return f"TickOutput(ok={self.ok}, pwm_us={self.pwm_us.tolist()})"


class ControlPipeline:
    """Estimator + observer + controller + allocator + thruster map, for one vehicle.

    ``push_position(t, xyz)`` / ``push_attitude(t, euler)`` feed time-stamped samples as they
    arrive; ``tick(t, ref)`` computes the PWM for time t.  ``tick(t, ref, eta_meas)`` pushes a
    full eta sample stamped t first (simulator style).  The kernel state is ``est``
    (EstimatorState), ``observer`` (ObserverState), ``cstate`` (with the gains:
    ``controller()``), ``allocation()`` and ``thr`` (ThrusterGrid); ``out`` holds the last tick's
    rows (``R_*``).
    """

    def __init__(self, vehicle, gains: Gains, kind: str | None = None, dt: float = 1e-3):
        self.vehicle = vehicle
        self.gains = gains
        self.kind = kind or gains.kind
        if self.kind != gains.kind:
            raise ValueError(f"gains are for {gains.kind!r}, not {self.kind!r}")
        self.dt = float(dt)
        self.vp = vehicle.params.pack()
        K1, K2 = observer_gains(self.vp)
        self.est = new_estimator(gains.window_position_s, gains.window_attitude_s,
                                 vehicle.allocator.P.shape[1])
        self.observer = ObserverState(np.zeros((len(OBS_ROWS), 6)), K1, K2, self.vp)
        self.cstate = np.zeros((CS_ROWS, 6))
        self.thr: ThrusterGrid = vehicle.thrusters.grid
        self.K_T = vehicle.allocator.K_T.astype(float)
        self.out = np.zeros((len(OUT_ROWS), 6))
        self._w6 = np.zeros(6)
        self._z3 = np.zeros(3)
        self._thrust = np.zeros(vehicle.allocator.P.shape[1])
        self._rec_pwm = np.zeros(vehicle.allocator.P.shape[1])   # defer_applied_pwm's held PWM
        self._rec_t = math.nan                                   # ... and its time (NaN: none held)
        self._arena()
        self._est_t, self._obs_t, self._thr_t = tuple(self.est), tuple(self.observer), tuple(self.thr)
        self._t_last: float | None = None
        # the longest step a tick integrates (observer, integrals): a late tick (a stalled loop)
        # is capped here, so one stall cannot throw the observer's explicit Euler step out of its
        # stable range; the daemon treats the stall itself as a fault (reset, failsafe)
        self.max_dt = max(self.dt, min(10.0 * self.dt, 0.05))

    def _arena(self) -> None:
        """Move the state :func:`_step_a` touches into the arena (``self._F``, ``self._I``): the
        named tuples, ``cstate``, ``out`` and the scratch vectors become views into it, so every
        other entry point keeps working on the same memory.  The vehicle's parameter pack must
        have the shape ``_VP_KINDS`` describes (checked: a change there must change _step_a)."""
        vp = self.vp
        kinds = tuple("s" if not isinstance(x, np.ndarray) else f"f{x.ndim}" for x in vp)
        if kinds != _VP_KINDS:
            raise ValueError(f"vehicle.params.pack() is {kinds}, the arena expects {_VP_KINDS}")
        e, o, g = self.est, self.observer, self.thr
        items = [("f2", e.tb), ("f3", e.yb), ("i2", e.meta), ("f2", e.es), ("f1", e.wt), ("f3", e.wh),
                 ("i1", e.wmeta), ("f1", e.win), ("f2", e.tr_x), ("f1", e.tr_t), ("f2", e.tr_f), ("i1", e.tr_meta),
                 ("f2", o.obs), ("f2", o.K1), ("f2", o.K2)]
        items += list(zip(_VP_KINDS, vp))
        items += [("f2", g.thrust_n), ("f2", g.pwm_us), ("i1", np.asarray(g.length, dtype=np.int64)),
                  ("s", g.pwm_min_us), ("s", g.pwm_neutral_us), ("s", g.pwm_max_us),
                  ("f2", self.cstate), ("f2", self.out), ("f1", self._w6), ("f1", self._rec_pwm), ("f1", self._thrust)]
        assert len(items) == A_ROWS
        self._F, self._I, v = _arena_build(items)
        self.est = EstimatorState(*v[:12])
        self.vp = tuple(v[A_VP:A_VP + 11])
        self.observer = ObserverState(v[A_OBS], v[A_K1], v[A_K2], self.vp)
        self.thr = ThrusterGrid(*v[A_THRUST_N:A_PWM_MAX + 1])
        self.cstate, self.out, self._w6, self._rec_pwm, self._thrust = v[A_CSTATE:A_THRUST + 1]

    # -- the kernel state ----------------------------------------------------------------
    @property
    def win(self) -> np.ndarray:
        """Estimator windows [position, attitude] s (writable in place)."""
        return self.est.win

    @property
    def obs(self) -> np.ndarray:
        """The observer's rows (``OBS_*``)."""
        return self.observer.obs

    def controller(self) -> ControllerState:
        self.flush_applied()
        g = self.gains
        return ControllerState(g.G, self.cstate, float(g.integral_limit), bool(g.use_current_feedforward))

    def allocation(self) -> Allocation:
        return Allocation(*self.vehicle.allocator.arrays(), self.K_T)

    def _ctl_t(self) -> tuple:
        g = self.gains
        return (g.G, self.cstate, float(g.integral_limit), bool(g.use_current_feedforward))

    # -- configuration -------------------------------------------------------------------
    def set_gains(self, axis: str, **values: float) -> None:
        self.gains.set(axis, **values)

    def set_thrust_model(self, dynamics, latency_s: float = 0.0) -> None:
        """Carry the thrusters' dynamics in the command history behind F_hat (eq. 26;
        liva_fsw.core.thrust_response): ``dynamics`` one ``ThrusterDynamics`` per thruster (the
        calibration file's ``vehicle.thrusters.dynamics``) and ``latency_s`` the board path's
        latency from send to output; ``None`` turns it off (the command is the force: the paper's
        thrusters).  The model restarts from zero thrust."""
        self.flush_applied()
        configure_thrust_response(self.est.tr_x, self.est.tr_meta, dynamics, latency_s)

    @property
    def thrust_model_on(self) -> bool:
        return bool(self.est.tr_meta[0])

    def set_capacity(self, capacity) -> None:
        self.vehicle.allocator.set_capacity(capacity)

    def reset(self, t: float | None = None, eta_meas=None) -> None:
        self.flush_applied()
        est_reset(self.est.meta, self.est.es)
        self.est.wmeta[:] = 0
        # (the thrust model is not reset: it follows the thrusters, which keep what was sent)
        self.cstate[:] = 0.0
        self.observer.obs[:] = 0.0
        self.out[:] = 0.0
        self._t_last = None
        if t is not None and eta_meas is not None:
            self.push_eta(t, eta_meas)

    def record_applied(self, t: float, thrust_n) -> None:
        """Tell the estimator which thrust really went out at time t (the daemon calls this when
        it hands PWM to the ESC, which may run slower than the control loop, or when it sends
        neutral).  The command history behind F_hat (eq. 26) then holds that command until the
        next call.  Must follow the tick at time t.  (``record_applied_kernel``, which the
        simulator calls at every slot with its wire's PWM read back through the table.)"""
        self.flush_applied()
        F = np.asarray(thrust_n, dtype=float)
        if F.shape != (self.vehicle.allocator.P.shape[1],):
            return
        _record_applied_t(float(t), np.ascontiguousarray(F), self._est_t, self._ctl_t(),
                          self.vehicle.allocator.arrays() + (self.K_T,), self.out)

    def reset_controller(self) -> None:
        """Clear the controller's and the observer's states (integrals, previous command,
        current estimate) but keep the estimator's samples and the command history they are
        paired with, so the next tick starts from fresh control states on valid estimates."""
        self.flush_applied()
        self.cstate[:] = 0.0
        self.observer.obs[:] = 0.0
        self._t_last = None

    # -- samples -------------------------------------------------------------------------
    def push_position(self, t: float, xyz) -> bool:
        return self._push(0, t, xyz)

    def push_attitude(self, t: float, euler) -> bool:
        return self._push(1, t, euler)

    def _push(self, g: int, t: float, sample) -> bool:
        self.flush_applied()
        v = np.asarray(sample, dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or not np.isfinite(t):
            return False
        return bool(_push_t(self._est_t, g, float(t), v, self._w6))

    def push_eta(self, t: float, eta) -> bool:
        eta = np.asarray(eta, dtype=float)
        return self.push_position(t, eta[:3]) & self.push_attitude(t, eta[3:])

    # -- the tick ------------------------------------------------------------------------
    def tick(self, t: float, ref, eta_meas=None, dt: float | None = None, hold: bool = False) -> TickOutput:
        """Compute the command for time t.  With ``hold=True`` the command is not assumed to reach
        the thrusters: call ``record_applied`` with what was really sent (see there)."""
        self.flush_applied()
        if eta_meas is not None:
            self.push_eta(t, eta_meas)
        if dt is None:
            dt = self.dt if self._t_last is None else t - self._t_last
        if dt > self.max_dt:
            dt = self.max_dt
        ref = np.asarray(ref, dtype=float)
        if ref.shape != (3, 6):
            raise ValueError(f"ref must be (3, 6) [r; r_dot; r_ddot], got {ref.shape}")
        ok = _tick_t(float(t), float(dt), ref, self._est_t, self._ctl_t(), self._obs_t,
                     self.vehicle.allocator.arrays() + (self.K_T,), self._thr_t, self.out, bool(hold))
        if ok:
            self._t_last = float(t)
        return TickOutput(bool(ok), self.out.copy())   # one copy: the pipeline's own out stays private

    def step(self, t: float, dt: float, ref: np.ndarray, att_t: float = math.nan, att=None,
             pos_t: float = math.nan, pos=None, hold_t: float = math.nan, hold_xyz=None,
             hold: bool = True) -> TickOutput:
        """The daemon's tick in one compiled call: push the attitude sample ``att`` stamped
        ``att_t``, the position fix ``pos`` at ``pos_t`` and a held position ``hold_xyz`` at
        ``hold_t`` (in that order; a NaN stamp, the default, pushes nothing), then
        :meth:`tick` at t with the measured ``dt``.  The samples must be finite float64 (3,)
        arrays and ``ref`` a (3, 6) float64 array (the caller checks the types; a non-finite
        sample is not pushed, a non-finite reference makes the tick not ok, with neutral PWM)."""
        z = self._z3
        rt = self._rec_t
        self._rec_t = math.nan
        g = self.gains
        ok = _step_a(t, dt, ref, self._F, self._I, g.G, float(g.integral_limit), bool(g.use_current_feedforward),
                     self.vehicle.allocator.arrays() + (self.K_T,), hold,
                     att_t, z if att is None else att, pos_t, z if pos is None else pos,
                     hold_t, z if hold_xyz is None else hold_xyz, rt)
        if ok:
            self._t_last = t
        return TickOutput(ok, self.out.copy())

    def defer_applied_pwm(self, t: float, pwm_us: np.ndarray) -> None:
        """:meth:`record_applied_pwm` of ``pwm_us`` sent at ``t``, done at the start of the next
        :meth:`step`'s compiled call instead of in a call of its own (one call from Python fewer
        per ESC send: about 5 us on the development machine).  The result is the same: every
        other method that reads or changes the state the record touches does a held record
        first (:meth:`flush_applied`), and a second one held before a step does the first."""
        if self._rec_t == self._rec_t:
            self.flush_applied()
        if pwm_us.shape != self._rec_pwm.shape:
            pwm_us = np.ascontiguousarray(pwm_us, dtype=float)
            if pwm_us.shape != self._rec_pwm.shape:
                return
        self._rec_pwm[:] = pwm_us
        self._rec_t = float(t)

    def flush_applied(self) -> None:
        """Do the record :meth:`defer_applied_pwm` holds, now (nothing if none is held)."""
        rt = self._rec_t
        if rt == rt:
            self._rec_t = math.nan
            self.record_applied_pwm(rt, self._rec_pwm)

    def record_applied_pwm(self, t: float, pwm_us: np.ndarray) -> bool:
        """:meth:`record_applied` of the PWM that went out (a float64 vector, one per thruster),
        read back through the calibration table in the same compiled call."""
        if self._rec_t == self._rec_t:
            self.flush_applied()
        if pwm_us.shape != self._thrust.shape or pwm_us.dtype != np.float64:
            pwm_us = np.ascontiguousarray(pwm_us, dtype=float)
            if pwm_us.shape != self._thrust.shape:
                return False
        est = self.est
        return _record_applied_pwm_t(t, pwm_us, self._thr_t, est.wt, est.wh, est.wmeta, est.tr_x, est.tr_t,
                                     est.tr_f, est.tr_meta, self.cstate,
                                     self.vehicle.allocator.P, self.K_T, self.out, self._thrust)

    def warm_up(self) -> None:
        """Load (or compile) the kernels :meth:`step` and :meth:`record_applied_pwm` call, on a
        scratch pipeline of the same vehicle (this one's state is not touched), so that the first
        tick of a loop does not pay for it."""
        import copy
        p = ControlPipeline(self.vehicle, copy.deepcopy(self.gains), self.kind, self.dt)
        z = np.zeros(3)
        ref = np.zeros((3, 6))
        for k in range(4):
            t = k * self.dt
            p.step(t, self.dt, ref, t, z, t, z, math.nan, None, hold=True)
            p.record_applied_pwm(t, np.full(p._thrust.shape[0], self.thr.pwm_neutral_us))
        p.tick(4 * self.dt, ref, dt=self.dt, hold=True)

    @property
    def axis_names(self) -> tuple[str, ...]:
        return DOF_NAMES
