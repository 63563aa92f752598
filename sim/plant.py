"""The simulated LIVA: eq. 5 + eq. 13 integrated with RK4, thrust from the PWM the thrusters
receive through the thruster table, per-thruster capacity (faults), external forces and the
ocean current.  This is the truth the simulated sensors read; controllers never see it directly.
"""
from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

from liva_fsw.core.kinematics import mv
from liva_fsw.core.model import current_body_t, rk4_step_t
from liva_fsw.core.thruster import ThrusterGrid, grid_pwm_to_force

PlantArrays = namedtuple("PlantArrays", "P vp grid F_maxf_n F_maxb_n capacity thrust_n")
PlantArrays.__doc__ = """The simulated vehicle for the compiled kernels: configuration matrix ``P``,
the TRUE rigid-body parameters ``vp`` (RigidBodyParams.pack), the TRUE thrusters' PWM -> thrust
``grid`` (ThrusterGrid) with their largest forward / reverse thrust, and per-thruster state:
``capacity`` now (faults, in place) and ``thrust_n``, the thrust each made over the last step."""


def plant_arrays(vehicle, params=None, truth_thrusters: bool = True) -> PlantArrays:
    """The plant of ``vehicle`` with ``params`` (default: the vehicle's own) and its true
    thrusters (``truth_thruster_grids``), or the calibration file's when ``truth_thrusters`` is
    False.  Capacity 1, no thrust yet."""
    grid = truth_thruster_grids(vehicle) if truth_thrusters else vehicle.thrusters.grid
    n = len(vehicle.thruster_names)
    return PlantArrays(vehicle.allocator.P, (params or vehicle.params).pack(), grid,
                       np.max(grid.thrust_n, axis=1), -np.min(grid.thrust_n, axis=1), np.ones(n), np.zeros(n))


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
def plant_step(eta, nu, pwm, v_c_n, f_ext_ned, plant, dt):
    """Advance the truth by dt (eq. 5 + eq. 13, RK4); returns (eta, nu) and leaves the thrust
    of each thruster in ``plant.thrust_n``.  f_ext_ned acts at CO, NED frame."""
    thrust_n = plant.thrust_n
    pwm_to_thrust(plant, pwm, thrust_n)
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
    P, vp, grid_t, F_maxf_n, F_maxb_n, capacity, thrust_n = plant_t
    return plant_step(eta, nu, pwm, v_c_n, f_ext_ned,
                      PlantArrays(P, vp, ThrusterGrid(*grid_t), F_maxf_n, F_maxb_n, capacity, thrust_n), dt)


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
    """

    def __init__(self, vehicle, params=None, eta0=None, nu0=None, truth_thrusters: bool = True):
        self.vehicle = vehicle
        self.arrays = plant_arrays(vehicle, params, truth_thrusters)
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
        pwm = np.ascontiguousarray(pwm_us, dtype=float)
        self.eta, self.nu = _plant_step_t(self.eta, self.nu, pwm, self.current_ned, self.f_ext_ned,
                                          self._arrays_t, float(dt))
        self.t += dt

    def step_thrust(self, dt: float, thrust_n) -> None:
        """Advance with given thruster forces (bypassing the PWM table)."""
        pwm = self.vehicle.thrusters.force_to_pwm(np.asarray(thrust_n, float))
        self.step(dt, pwm)
