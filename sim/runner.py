"""Closed-loop simulation of a scenario: the simulated LIVA around the flight pipeline.

Each step k (t = k dt, 1 kHz in the paper):
    sensors  eta_meas = eta_true + noise_k                       (the controllers see only this)
    control  tick_kernel(...) -> PWM                             (liva_fsw.core.pipeline, the flight code;
                                                                  force -> PWM by the calibration file)
    output   every esc_every-th tick the PWM goes on the wire; F_hat's command history records it
             read back through the calibration table (record_applied_kernel, as the daemon does)
    plant    PWM -> thrust (the simulated thruster's TRUE curve, capacity) -> eq. 13 over dt

The loop is compiled (numba) and runs in chunks of simulated time so a long run shows progress
and the tuner can stop a diverging run early.  Everything is logged at full rate into
preallocated arrays (no per-step allocation in Python); the log's fields are ``LOG_FIELDS``,
addressed only through the ``L_*`` constants, and the tick's output rows through
liva_fsw.core.pipeline's ``R_*``.
"""
from __future__ import annotations

import sys
import time
from collections import namedtuple
from dataclasses import dataclass

import numpy as np
from numba import njit

from liva_fsw.core import metrics as M
from liva_fsw.core.controllers import Gains, gains_scenario, load_gains
from liva_fsw.core.model import current_body_rows
from liva_fsw.core.pipeline import (R_ETA_HAT, R_F_HAT, R_NU_C_HAT, R_PWM_US, R_SATURATED, R_THRUST_N, R_U,
                                    R_U_THRUSTER, ControlPipeline, push_sample_kernel, record_applied_kernel,
                                    tick_kernel)
from liva_fsw.core.thruster import grid_pwm_to_force
from liva_fsw.core.trajectory import reference, sine_sum_eval
from liva_fsw.core.vehicle import Vehicle, load_vehicle

from liva_fsw.sim.plant import plant_arrays, plant_step
from liva_fsw.sim.scenarios import Realisation, Scenario, load_scenario, realise

LOG_FIELDS = ("eta", "ref", "eta_meas", "eta_hat", "F_hat", "u", "thrust_cmd", "thrust", "pwm",
              "u_thruster", "sat", "nu", "nu_c_b", "nu_c_hat")
_L = {k: i for i, k in enumerate(LOG_FIELDS)}
L_ETA = _L["eta"]                   # true state
L_REF = _L["ref"]
L_ETA_MEAS = _L["eta_meas"]
L_ETA_HAT = _L["eta_hat"]
L_F_HAT = _L["F_hat"]
L_U = _L["u"]
L_THRUST_CMD = _L["thrust_cmd"]     # F_T allocated
L_THRUST = _L["thrust"]             # what the plant's thrusters made
L_PWM = _L["pwm"]                   # the tick's PWM (the wire holds it from the next slot)
L_U_THRUSTER = _L["u_thruster"]
L_SAT = _L["sat"]
L_NU = _L["nu"]
L_NU_C_B = _L["nu_c_b"]             # filled after the run (current_in_body)
L_NU_C_HAT = _L["nu_c_hat"]

Scene = namedtuple("Scene", "ref_A ref_w ref_phase ref_offset ref_rate noise current_ned f_ext_ned fault_t fault_cap")
Scene.__doc__ = """One realisation of a scenario for the compiled loop: the reference's sine-sum
arrays (liva_fsw.core.trajectory), per step k the measurement noise (n, 6), the NED current
(n, 3) and external force (n, 3), and per thruster the fault's start time and capacity."""

Actuation = namedtuple("Actuation", "esc_every lat_steps wire dline")
Actuation.__doc__ = """The path from the tick to the thrusters: every ``esc_every``-th tick's PWM
goes on the ``wire`` (6,), the plant feels it ``lat_steps`` ticks later (``dline``, the
(lat_steps + 1, 6) delay line).  1 and 0 give the ideal path."""


@njit(cache=True)
def run_chunk(k0, k1, dt, eta, nu, scene, est, ctl, obs, alloc, thr, plant, act, out, log, diverge_m):
    """Steps k0..k1-1.  Returns (eta, nu, k_stop, status): status 0 ok, 1 non-finite, 2 diverged.

    ``scene``: Scene; ``est``, ``ctl``, ``obs``, ``alloc``, ``thr``: the pipeline's state
    (liva_fsw.core.pipeline); ``plant``: PlantArrays; ``act``: Actuation; ``out`` the tick's rows,
    ``log`` (n, len(LOG_FIELDS), 6).  Every tick is computed with ``hold`` and the slot ticks
    record what went on the wire, read back through the calibration table, as the applied
    command (record_applied_kernel): the daemon's definition of the command F_hat sees."""
    ref = np.empty((3, 6))
    n_thr = plant.P.shape[1]
    sent = np.empty(n_thr)
    y3 = np.empty(3)
    w6 = np.empty(6)
    # the fields the loop touches, once (a field read in the loop costs a reference count each)
    capacity, thrust_n = plant.capacity, plant.thrust_n
    noise, current_ned, f_ext_ned = scene.noise, scene.current_ned, scene.f_ext_ned
    fault_t, fault_cap = scene.fault_t, scene.fault_cap
    esc_every, lat_steps, wire, dline = act
    L = dline.shape[0]
    for k in range(k0, k1):
        t = k * dt
        sine_sum_eval(t, scene.ref_A, scene.ref_w, scene.ref_phase, scene.ref_offset, scene.ref_rate, ref)
        eta_meas = eta + noise[k]
        for g in range(2):
            for i in range(3):
                y3[i] = eta_meas[3 * g + i]
            push_sample_kernel(est, g, t, y3, w6)
        ok = tick_kernel(t, dt, ref, est, ctl, obs, alloc, thr, out, True)
        for i in range(n_thr):
            capacity[i] = fault_cap[i] if t >= fault_t[i] else 1.0
        if (k % esc_every) == 0:
            for i in range(6):
                wire[i] = out[R_PWM_US, i]
            grid_pwm_to_force(thr, wire, sent)              # the daemon: pwm_to_force(sent_pwm)
            record_applied_kernel(t, sent, est, ctl, alloc, out)
        for i in range(6):
            dline[k % L, i] = wire[i]
        pwm = dline[(k - lat_steps) % L] if k >= lat_steps else dline[L - 1]
        eta_new, nu_new = plant_step(eta, nu, pwm, current_ned[k], f_ext_ned[k], plant, dt)
        # log (state at t, commands computed at t)
        for i in range(6):
            log[k, L_ETA, i] = eta[i]
            log[k, L_REF, i] = ref[0, i]
            log[k, L_ETA_MEAS, i] = eta_meas[i]
            log[k, L_ETA_HAT, i] = out[R_ETA_HAT, i]
            log[k, L_F_HAT, i] = out[R_F_HAT, i]
            log[k, L_U, i] = out[R_U, i]
            log[k, L_THRUST_CMD, i] = out[R_THRUST_N, i]
            log[k, L_THRUST, i] = thrust_n[i]
            log[k, L_PWM, i] = out[R_PWM_US, i]
            log[k, L_U_THRUSTER, i] = out[R_U_THRUSTER, i]
            log[k, L_SAT, i] = out[R_SATURATED, i]
            log[k, L_NU, i] = nu[i]
            log[k, L_NU_C_HAT, i] = out[R_NU_C_HAT, i]
        if not ok:
            return eta_new, nu_new, k + 1, 1
        eta = eta_new
        nu = nu_new
        if not (np.all(np.isfinite(eta)) and np.all(np.isfinite(nu))):
            return eta, nu, k + 1, 1
        for i in range(3):
            if abs(eta[i] - ref[0, i]) > diverge_m:
                return eta, nu, k + 1, 2
    return eta, nu, k1, 0


def with_scenario_model(vehicle: Vehicle, sc: Scenario) -> Vehicle:
    """The vehicle as the scenario's ``[model]`` wants it: ``paper_ac_sign`` (eq. 13's A_c term
    with the paper's sign) for the observer's model as well as the plant's."""
    if sc.paper_ac_sign is None or sc.paper_ac_sign == vehicle.params.paper_ac_sign:
        return vehicle
    from dataclasses import replace
    return replace(vehicle, params=replace(vehicle.params, paper_ac_sign=bool(sc.paper_ac_sign)))


def current_in_body(eta: np.ndarray, cur_ned: np.ndarray) -> np.ndarray:
    """nu_c^b (eq. 10) for a whole log at once: R_b^n(Theta)^T v_c^n per row, padded to 6 (the
    plant's own ``current_body``, so the log holds the current the plant felt)."""
    return current_body_rows(np.ascontiguousarray(eta, dtype=float), np.ascontiguousarray(cur_ned, dtype=float))


@dataclass
class RunResult:
    scenario: str
    controller: str
    seed: int
    dt: float
    n: int                      # steps completed
    status: str                 # "ok", "non-finite", "diverged"
    t: np.ndarray
    log: dict                   # field -> (n, 6) array
    metrics: dict
    wall_s: float


def simulate(scenario: str | Scenario = "tracking", controller: str = "hybrid", *,
             seed: int | None = None, duration_s: float | None = None, gains: Gains | None = None,
             vehicle: Vehicle | None = None, use_current_feedforward: bool | None = None,
             progress: bool = False, diverge_m: float = 50.0, chunk_s: float = 1.0) -> RunResult:
    """Fly one scenario with one controller; returns the full-rate log and the paper's metrics."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    vehicle = with_scenario_model(vehicle or load_vehicle(), sc)
    gains = gains or load_gains(controller, scenario=gains_scenario(sc.name))
    if use_current_feedforward is not None:
        gains.use_current_feedforward = bool(use_current_feedforward)
    ref = reference(sc.reference)
    r0 = ref.eval(0.0)[0]
    rl: Realisation = realise(sc, vehicle.params, vehicle.thruster_names, r0, seed=seed, duration_s=duration_s)
    pipe = ControlPipeline(vehicle, gains, controller, rl.dt)
    pipe.vehicle.allocator.set_capacity(np.ones(6))
    eta = rl.eta0.copy()
    nu = np.zeros(6)
    al = vehicle.allocator
    plant = plant_arrays(vehicle, rl.plant_params)      # the plant's true parameters and thrusters
    scene = Scene(*ref.arrays(), rl.noise, rl.current_ned, rl.f_ext_ned, rl.fault_t, rl.fault_cap)
    log = np.zeros((rl.n, len(LOG_FIELDS), 6))   # step-major: one step's record is contiguous
    wire = np.full(6, vehicle.thrusters.pwm_neutral_us)
    lat_steps = max(0, int(round(sc.actuation_latency_s * sc.rate_hz)))
    act = Actuation(max(1, int(round(sc.rate_hz / sc.esc_rate_hz))), lat_steps, wire,
                    np.tile(wire, (lat_steps + 1, 1)))
    ctl = pipe.controller()
    k, status = 0, 0
    chunk = max(1, int(round(chunk_s / rl.dt)))
    known = sorted(rl.known_faults)
    cap_known = np.ones(6)
    t0 = time.perf_counter()
    while k < rl.n and status == 0:
        t_now = k * rl.dt
        for (tf, i, c) in known:
            if tf <= t_now + 1e-12 and cap_known[i] != c:
                cap_known[i] = c
                al.set_capacity(cap_known)
        k1 = min(rl.n, k + chunk)
        for (tf, i, c) in known:          # end the chunk at a known fault's start
            kf = int(np.ceil(tf / rl.dt - 1e-9))
            if k < kf < k1:
                k1 = kf
        eta, nu, k, status = run_chunk(k, k1, rl.dt, eta, nu, scene, pipe.est, ctl, pipe.observer,
                                       pipe.allocation(), pipe.thr, plant, act, pipe.out, log, diverge_m)
        if progress and (k % (10 * chunk) == 0 or k >= rl.n or status):
            print(f"  {sc.name}/{controller}: {k * rl.dt:6.1f} / {rl.n * rl.dt:.0f} s simulated",
                  file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    al.set_capacity(np.ones(6))
    logd = {f: np.ascontiguousarray(log[:k, i]) for i, f in enumerate(LOG_FIELDS)}
    logd["nu_c_b"] = current_in_body(logd["eta"], rl.current_ned[:k])     # L_NU_C_B
    t = np.arange(k) * rl.dt
    st = {0: "ok", 1: "non-finite", 2: "diverged"}[int(status)]
    met = M.paper_metrics(t, logd["eta"], logd["ref"], logd["u_thruster"]) if k > 1 else {}
    return RunResult(sc.name, controller, seed if seed is not None else sc.seed, rl.dt, k, st,
                     t, logd, met, wall)
