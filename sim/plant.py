"""The simulated LIVA: eq. 5 + eq. 13 integrated with RK4, thrust from the PWM the thrusters
receive through the thruster table, per-thruster capacity (faults), external forces and the
ocean current.  This is the truth the simulated sensors read; controllers never see it directly.

Thrusters with dynamics (optional, ``dynamics=`` of :func:`plant_arrays`; a scenario's
``[actuation] thruster_dynamics = true`` takes them from the vehicle's calibration file, the
``[[dynamics]]`` that ``liva-fsw calib thrusters step`` writes, see liva_fsw.core.thruster):
per thruster i, every physics step of length dt,

    p_i(t)     = the PWM on the wire at t - T_d,i          (dead time, whole steps)
    F_ss,i     = table(p_i), limited by the capacity      (the true curve)
    F_i       += clamp(a (F_ss,i - F_i), +-S_i dt)        (first order, slew limit S_i)
    a          = 1 - exp(-dt / tau_up,i)   while |F| grows toward F_ss (same sign)
               = 1 - exp(-dt / tau_down,i) otherwise (falling, or through zero)

the same model as the simulated bench thruster (liva_fsw.sim.thruster_bench) whose step response
the calibration fits.  F_i is held over the RK4 step.  Without dynamics the thrust follows the
PWM within the step, as the paper's simulation does.  Nothing is allocated per step: the PWM
history is a ring of ``max(T_d) / dt + 1`` rows made once.
"""
from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

from liva_fsw.core.kinematics import mv
from liva_fsw.core.model import current_body_t, rk4_step_t
from liva_fsw.core.thruster import ThrusterGrid, grid_pwm_to_force

PlantArrays = namedtuple("PlantArrays", "P vp grid F_maxf_n F_maxb_n capacity thrust_n "
                                        "dyn_on a_up a_down slew_step_n dead_steps pwm_hist hist_k scratch")
PlantArrays.__doc__ = """The simulated vehicle for the compiled kernels: configuration matrix ``P``,
the TRUE rigid-body parameters ``vp`` (RigidBodyParams.pack), the TRUE thrusters' PWM -> thrust
``grid`` (ThrusterGrid) with their largest forward / reverse thrust, and per-thruster state:
``capacity`` now (faults, in place) and ``thrust_n``, the thrust each made over the last step.
The thrusters' dynamics (module docstring): ``dyn_on`` (1,) int (0: none), per thruster
``a_up`` / ``a_down`` (1 - exp(-dt/tau)), ``slew_step_n`` (largest change per step, N),
``dead_steps`` (dead time in steps, int), the PWM ring ``pwm_hist`` (D, n) and its step counter
``hist_k`` (1,) int, and ``scratch`` (2, n), the step's working rows (no allocation per step)."""


def plant_arrays(vehicle, params=None, truth_thrusters: bool = True, dynamics=None,
                 dt: float = 1e-3) -> PlantArrays:
    """The plant of ``vehicle`` with ``params`` (default: the vehicle's own) and its true
    thrusters (``truth_thruster_grids``), or the calibration file's when ``truth_thrusters`` is
    False.  Capacity 1, no thrust yet.

    ``dynamics``: None (thrust follows the PWM within the step), True (the vehicle's calibration
    file's ``ThrusterModel.dynamics``) or one ``ThrusterDynamics`` per thruster; ``dt`` is the
    physics step they are discretised for (the step every ``plant_step`` call must use)."""
    grid = truth_thruster_grids(vehicle) if truth_thrusters else vehicle.thrusters.grid
    n = len(vehicle.thruster_names)
    dyn = _dynamics_arrays(vehicle, dynamics, dt, n)
    return PlantArrays(vehicle.allocator.P, (params or vehicle.params).pack(), grid,
                       np.max(grid.thrust_n, axis=1), -np.min(grid.thrust_n, axis=1), np.ones(n), np.zeros(n),
                       *dyn)


def _dynamics_arrays(vehicle, dynamics, dt: float, n: int) -> tuple:
    neutral = float(vehicle.thrusters.pwm_neutral_us)
    if dynamics is None or dynamics is False:
        return (np.zeros(1, dtype=np.int64), np.ones(n), np.ones(n), np.full(n, np.inf),
                np.zeros(n, dtype=np.int64), np.full((1, n), neutral), np.zeros(1, dtype=np.int64), np.zeros((2, n)))
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"thruster dynamics need a positive physics step, got dt = {dt!r}")
    dyns = tuple(vehicle.thrusters.dynamics) if dynamics is True else tuple(dynamics)
    if len(dyns) != n or any(d is None for d in dyns):
        raise ValueError(f"thruster dynamics: one entry per thruster ({n}), got {len(dyns)}")

    def a_of(tau: float) -> float:
        return 1.0 - float(np.exp(-dt / tau)) if tau > 0 else 1.0
    a_up = np.array([a_of(d.spin_up_time_constant_s) for d in dyns])
    a_dn = np.array([a_of(d.spin_down_time_constant_s) for d in dyns])
    slew = np.array([d.slew_limit_n_per_s * dt for d in dyns])
    dead = np.array([int(round(d.dead_time_s / dt)) for d in dyns], dtype=np.int64)
    hist = np.full((int(dead.max()) + 1, n), neutral)
    return (np.ones(1, dtype=np.int64), a_up, a_dn, slew, dead, hist, np.zeros(1, dtype=np.int64), np.zeros((2, n)))


@njit(cache=True)
def pwm_to_thrust(plant, pwm, out):
    """Thrust each thruster makes for its PWM (the true table, ``grid_pwm_to_force``), limited by
    its capacity: a thruster at capacity c gives at most c of its range in either direction."""
    grid_pwm_to_force(plant.grid, pwm, out)
    cap, F_maxf, F_maxb = plant.capacity, plant.F_maxf_n, plant.F_maxb_n
    for i in range(out.shape[0]):
        f = out[i]
        hi = cap[i] * F_maxf[i]
        lo = -cap[i] * F_maxb[i]
        if f > hi:
            f = hi
        elif f < lo:
            f = lo
        out[i] = f


@njit(cache=True)
def thrusters_step(plant, pwm):
    """The thrust each thruster makes over the coming step for the PWM on the wire now, into
    ``plant.thrust_n``: the table at once without dynamics; with them dead time, first order
    (spin-up / spin-down) and slew limit (module docstring), the state being ``thrust_n``."""
    thrust_n = plant.thrust_n
    if plant.dyn_on[0] == 0:
        pwm_to_thrust(plant, pwm, thrust_n)
        return
    hist, dead = plant.pwm_hist, plant.dead_steps
    D = hist.shape[0]
    n = thrust_n.shape[0]
    k = plant.hist_k[0]
    row = k % D
    for i in range(n):
        hist[row, i] = pwm[i]
    delayed = plant.scratch[0]
    f_ss = plant.scratch[1]
    for i in range(n):
        delayed[i] = hist[(k - dead[i]) % D, i]        # the ring starts full of neutral
    plant.hist_k[0] = k + 1
    pwm_to_thrust(plant, delayed, f_ss)
    a_up, a_dn, slew = plant.a_up, plant.a_down, plant.slew_step_n
    for i in range(n):
        f = thrust_n[i]
        target = f_ss[i]
        if abs(target) > abs(f) and target * f >= 0.0:
            df = a_up[i] * (target - f)                # spinning up
        else:
            df = a_dn[i] * (target - f)                # spinning down (or through zero)
        if df > slew[i]:
            df = slew[i]
        elif df < -slew[i]:
            df = -slew[i]
        thrust_n[i] = f + df


@njit(cache=True)
def plant_step(eta, nu, pwm, v_c_n, f_ext_ned, plant, dt):
    """Advance the truth by dt (eq. 5 + eq. 13, RK4); returns (eta, nu) and leaves the thrust
    of each thruster in ``plant.thrust_n``.  f_ext_ned acts at CO, NED frame."""
    thrust_n = plant.thrust_n
    thrusters_step(plant, pwm)
    tau = mv(plant.P, thrust_n)                        # tau_c = P F_T (eq. 23)
    # external force: NED -> body
    fb = current_body_t(eta, f_ext_ned)
    e, n = rk4_step_t(eta, nu, v_c_n, (tau[0] + fb[0], tau[1] + fb[1], tau[2] + fb[2], tau[3], tau[4], tau[5]),
                      plant.vp, dt)
    eta_new = np.empty(6)
    nu_new = np.empty(6)
    for i in range(6):
        eta_new[i] = e[i]
        nu_new[i] = n[i]
    return eta_new, nu_new


@njit(cache=True)
def _plant_step_t(eta, nu, pwm, v_c_n, f_ext_ned, plant_t, dt):
    """``plant_step`` for Python callers: the plant as a plain tuple (numba types a plain tuple in
    C, a namedtuple in Python), rebuilt here."""
    (P, vp, grid_t, F_maxf_n, F_maxb_n, capacity, thrust_n, dyn_on, a_up, a_down, slew_step_n, dead_steps,
     pwm_hist, hist_k, scratch) = plant_t
    return plant_step(eta, nu, pwm, v_c_n, f_ext_ned,
                      PlantArrays(P, vp, ThrusterGrid(*grid_t), F_maxf_n, F_maxb_n, capacity, thrust_n, dyn_on,
                                  a_up, a_down, slew_step_n, dead_steps, pwm_hist, hist_k, scratch), dt)


def truth_thruster_grids(vehicle, path=None) -> ThrusterGrid:
    """The simulated thrusters' TRUE PWM -> thrust curve: the simulated bench thruster's data file
    (``liva_fsw/data/sim_bench_thruster.toml``, [thruster] pwm_us / thrust_n), the same thruster
    the bench tool calibrated.  The controllers map force -> PWM with the calibration file, so the
    simulation carries the calibration's real error instead of inverting its own table.  (Its PWM
    range is the table's; neutral is the vehicle's.)"""
    from liva_fsw.core.config import Section, data_path, load_toml
    path = path or data_path("sim_bench_thruster.toml")
    sec = Section(load_toml(path), path).sub("thruster")
    pwm = sec.vector("pwm_us")
    thr = sec.vector("thrust_n", len(pwm))
    n = len(vehicle.thruster_names)
    return ThrusterGrid(np.tile(thr, (n, 1)), np.tile(pwm, (n, 1)), np.full(n, len(pwm), dtype=np.int64),
                        float(pwm[0]), float(vehicle.thrusters.pwm_neutral_us), float(pwm[-1]))


class Plant:
    """Python face of the simulated vehicle for the daemon's simulated backend.

    ``Plant(vehicle, params=None, eta0=None)``; ``step(dt, pwm_us)`` or ``step_thrust(dt, F)``;
    ``current_ned`` and ``f_ext_ned`` may be set at any time; ``capacity`` per thruster.
    ``dynamics`` (None, True: the calibration file's, or one ThrusterDynamics per thruster) with
    ``dt``, the physics step every ``step`` then uses (:func:`plant_arrays`).
    """

    def __init__(self, vehicle, params=None, eta0=None, nu0=None, truth_thrusters: bool = True,
                 dynamics=None, dt: float = 1e-3):
        self.vehicle = vehicle
        self.arrays = plant_arrays(vehicle, params, truth_thrusters, dynamics, dt)
        self.dynamics_dt = float(dt) if self.arrays.dyn_on[0] else None
        self._arrays_t = self.arrays[:2] + (tuple(self.arrays.grid),) + self.arrays[3:]
        self.vp = self.arrays.vp
        self.eta = np.zeros(6) if eta0 is None else np.asarray(eta0, float).copy()
        self.nu = np.zeros(6) if nu0 is None else np.asarray(nu0, float).copy()
        self.current_ned = np.zeros(3)
        self.f_ext_ned = np.zeros(3)
        self.t = 0.0

    @property
    def capacity(self) -> np.ndarray:
        return self.arrays.capacity

    @capacity.setter
    def capacity(self, value) -> None:
        self.arrays.capacity[:] = value

    @property
    def thrust_n(self) -> np.ndarray:
        """What each thruster made over the last step, N."""
        return self.arrays.thrust_n

    def step(self, dt: float, pwm_us) -> None:
        if self.dynamics_dt is not None and abs(dt - self.dynamics_dt) > 1e-9 * self.dynamics_dt:
            raise ValueError(f"this plant's thruster dynamics are discretised for dt = {self.dynamics_dt:g} s, "
                             f"got dt = {dt:g} s")
        pwm = np.ascontiguousarray(pwm_us, dtype=float)
        self.eta, self.nu = _plant_step_t(self.eta, self.nu, pwm, self.current_ned, self.f_ext_ned,
                                          self._arrays_t, float(dt))
        self.t += dt

    def step_thrust(self, dt: float, thrust_n) -> None:
        """Advance with given thruster forces (bypassing the PWM table)."""
        pwm = self.vehicle.thrusters.force_to_pwm(np.asarray(thrust_n, float))
        self.step(dt, pwm)
