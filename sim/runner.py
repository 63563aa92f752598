"""Closed-loop simulation of a scenario: the simulated LIVA around the flight pipeline.

Each step k (t = k dt, 1 kHz in the paper):
    sensors  eta_meas = eta_true + noise_k                       (the controllers see only this)
             pushed into the estimator at each sensor's rate and latency with its stamp (Sensing;
             the paper's scenarios: every step, no latency)
    control  tick_kernel(...) -> PWM                             (liva_fsw.core.pipeline, the flight code;
                                                                  force -> PWM by the calibration file)
    output   every esc_every-th tick the PWM goes on the wire; F_hat's command history records it
             read back through the calibration table (record_applied_kernel, as the daemon does);
             the board outputs it after that command's latency (Actuation)
    plant    PWM -> thrust (the simulated thruster's TRUE curve, capacity; with the scenario's
             thruster_dynamics dead time, spin-up/-down and slew limit) -> eq. 13 over dt

The realistic path (a scenario's [actuation] and [sensors], see sim/scenarios.py): the board's
update rate (esc_rate_hz) and per-command latency (latency_s, latency_p99_s: ArduSub's measured
override -> output spread), the IMU's rate, latency and stamp (VN-100: 200 Hz, stamped at
reception by the driver) and the camera's (30 fps, 50 ms, stamped at capture by the pose mapper),
as the daemon gets them from its drivers.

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
from liva_fsw.core.controllers import Gains, load_gains
from liva_fsw.core.model import current_body_rows
from liva_fsw.core.pipeline import (R_ETA_HAT, R_F_HAT, R_NU_C_HAT, R_PWM_US, R_SATURATED, R_THRUST_N, R_U,
                                    R_U_THRUSTER, ControlPipeline, push_sample_kernel, record_applied_kernel,
                                    tick_kernel)
from liva_fsw.core.thruster import grid_pwm_to_force
from liva_fsw.core.trajectory import reference, sine_sum_eval
from liva_fsw.core.vehicle import Vehicle, load_vehicle

from liva_fsw.sim.plant import plant_arrays, plant_step
from liva_fsw.sim.scenarios import Realisation, Scenario, load_scenario, realise, scenario_gains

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

Actuation = namedtuple("Actuation", "esc_every wire slot_lat q_pwm q_k q_state plant_pwm")
Actuation.__doc__ = """The path from the tick to the thrusters: every ``esc_every``-th tick's PWM
goes on the ``wire`` (6,); the command of slot j reaches the board's output ``slot_lat[j]`` steps
later (int64 per slot), in order (a FIFO ``q_pwm`` (Q, 6) / ``q_k`` (Q,) of the step each goes
out, ``q_state`` = [head, count]); ``plant_pwm`` (6,) is what the board outputs now.  esc_every 1
and latency 0 give the ideal path."""

Sensing = namedtuple("Sensing", "period lat capture_stamp eta_ring seen")
Sensing.__doc__ = """The sensors the estimator hears, per group g (0 position: the camera, 1
attitude: the IMU): a sample every ``period[g]`` steps, measured at step kc and pushed
``lat[g]`` steps later, stamped kc dt (``capture_stamp[g]`` = 1) or at its arrival (0); the
truth of the last ``eta_ring.shape[0]`` steps is kept in the ring ``eta_ring``; ``seen`` (2,)
counts the samples pushed per group.  Until both groups have one, a tick has no estimate and
leaves the PWM neutral (the daemon's ticks before its sensors speak).  Periods 1, latencies 0:
every step, as in the paper."""


@njit(cache=True)
def run_chunk(k0, k1, dt, eta, nu, scene, est, ctl, obs, alloc, thr, plant, act, sens, out, log, diverge_m):
    """Steps k0..k1-1.  Returns (eta, nu, k_stop, status): status 0 ok, 1 non-finite, 2 diverged.

    ``scene``: Scene; ``est``, ``ctl``, ``obs``, ``alloc``, ``thr``: the pipeline's state
    (liva_fsw.core.pipeline); ``plant``: PlantArrays; ``act``: Actuation; ``sens``: Sensing;
    ``out`` the tick's rows,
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
    esc_every, wire, slot_lat, q_pwm, q_k, q_state, pwm = act
    Q = q_k.shape[0]
    period, lat, capture_stamp, eta_ring, seen = sens
    R = eta_ring.shape[0]
    for k in range(k0, k1):
        t = k * dt
        sine_sum_eval(t, scene.ref_A, scene.ref_w, scene.ref_phase, scene.ref_offset, scene.ref_rate, ref)
        eta_meas = eta + noise[k]
        for i in range(6):
            eta_ring[k % R, i] = eta[i]
        for g in range(2):
            kc = k - lat[g]                                 # the step this sample was measured at
            if kc >= 0 and kc % period[g] == 0:
                row = kc % R
                for i in range(3):
                    y3[i] = eta_ring[row, 3 * g + i] + noise[kc, 3 * g + i]
                push_sample_kernel(est, g, kc * dt if capture_stamp[g] else t, y3, w6)
                seen[g] += 1
        ok = tick_kernel(t, dt, ref, est, ctl, obs, alloc, thr, out, True)
        if not ok and (seen[0] == 0 or seen[1] == 0):
            ok = True                                       # no estimate yet: neutral PWM, go on
        for i in range(n_thr):
            capacity[i] = fault_cap[i] if t >= fault_t[i] else 1.0
        if (k % esc_every) == 0:
            for i in range(6):
                wire[i] = out[R_PWM_US, i]
            grid_pwm_to_force(thr, wire, sent)              # the daemon: pwm_to_force(sent_pwm)
            record_applied_kernel(t, sent, est, ctl, alloc, out)
            # the board outputs it after its latency, in order
            ka = k + slot_lat[k // esc_every]
            head, cnt = q_state[0], q_state[1]
            if cnt > 0 and ka < q_k[(head + cnt - 1) % Q]:
                ka = q_k[(head + cnt - 1) % Q]
            if cnt == Q:                                    # full: the oldest goes out now
                for i in range(6):
                    pwm[i] = q_pwm[head, i]
                head = (head + 1) % Q
                cnt -= 1
            tail = (head + cnt) % Q
            for i in range(6):
                q_pwm[tail, i] = wire[i]
            q_k[tail] = ka
            q_state[0], q_state[1] = head, cnt + 1
        while q_state[1] > 0 and q_k[q_state[0]] <= k:
            head = q_state[0]
            for i in range(6):
                pwm[i] = q_pwm[head, i]
            q_state[0] = (head + 1) % Q
            q_state[1] -= 1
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


def actuation(sc: Scenario, rl: Realisation, neutral_us: float) -> Actuation:
    """The ESC path of a scenario's realisation: its slot rate and each slot's latency in steps."""
    esc_every = max(1, int(round(sc.rate_hz / sc.esc_rate_hz)))
    lat = rl.slot_latency_s if rl.slot_latency_s is not None else np.full(rl.n // esc_every + 2, sc.actuation_latency_s)
    slot_lat = np.maximum(0, np.round(np.asarray(lat, float) * sc.rate_hz)).astype(np.int64)
    Q = int(slot_lat.max(initial=0)) // esc_every + 2
    wire = np.full(6, float(neutral_us))
    return Actuation(esc_every, wire, slot_lat, np.tile(wire, (Q, 1)), np.zeros(Q, dtype=np.int64),
                     np.zeros(2, dtype=np.int64), wire.copy())


def sensing(sc: Scenario) -> Sensing:
    """The sensor schedule of a scenario's [sensors]: group 0 the camera (position), 1 the IMU."""
    def steps(rate_hz: float) -> int:
        return max(1, int(round(sc.rate_hz / rate_hz))) if rate_hz else 1
    period = np.array([steps(sc.camera_rate_hz), steps(sc.imu_rate_hz)], dtype=np.int64)
    lat = np.array([int(round(sc.camera_latency_s * sc.rate_hz)), int(round(sc.imu_latency_s * sc.rate_hz))],
                   dtype=np.int64)
    cap = np.array([sc.camera_stamp == "capture", sc.imu_stamp == "capture"], dtype=np.int64)
    return Sensing(period, lat, cap, np.zeros((int(lat.max()) + 1, 6)), np.zeros(2, dtype=np.int64))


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
    cpu_s: float = float("nan")  # CPU time of this thread in the compiled loop (wall_s less what others took)


def simulate(scenario: str | Scenario = "tracking", controller: str = "hybrid", *,
             seed: int | None = None, duration_s: float | None = None, gains: Gains | None = None,
             vehicle: Vehicle | None = None, use_current_feedforward: bool | None = None,
             progress: bool = False, diverge_m: float = 50.0, chunk_s: float = 1.0) -> RunResult:
    """Fly one scenario with one controller; returns the full-rate log and the paper's metrics."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    vehicle = with_scenario_model(vehicle or load_vehicle(), sc)
    gains = gains or load_gains(controller, scenario=scenario_gains(sc))
    if use_current_feedforward is not None:
        gains.use_current_feedforward = bool(use_current_feedforward)
    ref = reference(sc.reference)
    r0 = ref.eval(0.0)[0]
    rl: Realisation = realise(sc, vehicle.params, vehicle.thruster_names, r0, seed=seed, duration_s=duration_s)
    pipe = ControlPipeline(vehicle, gains, controller, rl.dt)
    if sc.thruster_dynamics and sc.thrust_model:
        # F_hat's history carries the calibration's model of the thrusters (core.thrust_response),
        # as the vehicle's daemon does: dead time + the board's median latency, first order, slew
        pipe.set_thrust_model(vehicle.thrusters.dynamics, sc.actuation_latency_s)
    pipe.vehicle.allocator.set_capacity(np.ones(6))
    eta = rl.eta0.copy()
    nu = np.zeros(6)
    al = vehicle.allocator
    # the plant's true parameters and thrusters (with the calibration file's dynamics if asked)
    plant = plant_arrays(vehicle, rl.plant_params, dynamics=True if sc.thruster_dynamics else None, dt=rl.dt)
    scene = Scene(*ref.arrays(), rl.noise, rl.current_ned, rl.f_ext_ned, rl.fault_t, rl.fault_cap)
    log = np.zeros((rl.n, len(LOG_FIELDS), 6))   # step-major: one step's record is contiguous
    act = actuation(sc, rl, vehicle.thrusters.pwm_neutral_us)
    sens = sensing(sc)
    ctl = pipe.controller()
    k, status = 0, 0
    chunk = max(1, int(round(chunk_s / rl.dt)))
    known = sorted(rl.known_faults)
    cap_known = np.ones(6)
    t0, c0 = time.perf_counter(), time.thread_time()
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
                                       pipe.allocation(), pipe.thr, plant, act, sens, pipe.out, log, diverge_m)
        if progress and (k % (10 * chunk) == 0 or k >= rl.n or status):
            print(f"  {sc.name}/{controller}: {k * rl.dt:6.1f} / {rl.n * rl.dt:.0f} s simulated",
                  file=sys.stderr, flush=True)
    wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    al.set_capacity(np.ones(6))
    logd = {f: np.ascontiguousarray(log[:k, i]) for i, f in enumerate(LOG_FIELDS)}
    logd["nu_c_b"] = current_in_body(logd["eta"], rl.current_ned[:k])     # L_NU_C_B
    t = np.arange(k) * rl.dt
    st = {0: "ok", 1: "non-finite", 2: "diverged"}[int(status)]
    met = M.paper_metrics(t, logd["eta"], logd["ref"], logd["u_thruster"]) if k > 1 else {}
    return RunResult(sc.name, controller, seed if seed is not None else sc.seed, rl.dt, k, st,
                     t, logd, met, wall, cpu)
