"""Benchmarks of the core (issue 2's performance figures): simulator speed, control-tick cost,
and one tuning run.  Measured, never asserted in tests."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from liva_fsw.core.constants import SCENARIOS


def _machine() -> dict:
    return {"cpus": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2)}


def bench_daemon_tick(args) -> dict:
    """The daemon's whole tick on the simulated backend (fast clock: no waiting, so the figure is
    the work alone), with the flight log and the zenoh telemetry on: ``liva-fsw run --sim`` for
    20 s (5 s with --quick), the loop's whole pass per tick (tick, log record, telemetry hand-off)."""
    import dataclasses
    from pathlib import Path
    from liva_fsw.app.daemon import Daemon, run_daemon
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.sim.backend import SimBackend
    tmp = Path(tempfile.mkdtemp(prefix="lzt"))
    cfg = load_daemon_config(None)
    cfg = cfg.with_(mission=dataclasses.replace(cfg.mission, duration_s=5.0 if args.quick else 20.0),
                    telemetry=dataclasses.replace(cfg.telemetry, listen=(f"unixsock-stream/{tmp}/z.sock",)),
                    log=dataclasses.replace(cfg.log, dir=str(tmp)))
    l0 = round(os.getloadavg()[0], 2)
    d = Daemon(cfg, backend=SimBackend(cfg), log_path=tmp / "t.mcap", record_timing=True, quiet=True)
    # the daemon holds its PM QoS CPU latency request on a real-time clock (the vehicle's); the
    # fast clock here stands in for the work alone, so the run holds the same request
    from liva_fsw.app.daemon.clock import CpuLatencyRequest
    req = CpuLatencyRequest(cfg.cpu_latency_us) if cfg.cpu_latency_us >= 0 else None
    latency_note = req.open() if req is not None else "none ([daemon] cpu_latency_us = -1)"
    try:
        code = run_daemon(d)
    finally:
        if req is not None:
            req.close()
    a = np.array(d.stats.all_cmp) * 1e6
    c = np.array(d.stats.all_cpu) * 1e6

    def q(x):
        return {"median": round(float(np.median(x)), 1), "p90": round(float(np.percentile(x, 90)), 1),
                "p99": round(float(np.percentile(x, 99)), 1), "max": round(float(x.max()), 1),
                "over_100us_pct": round(100 * float(np.mean(x > 100.0)), 2)} if x.size else {}
    return {"exit_code": code, "ticks": int(a.size), "log": True, "telemetry": True, "clock": "fast",
            "what": "the loop's whole pass per tick: tick, log record, telemetry hand-off, commands",
            "tick_us": q(a), "tick_cpu_us": q(c), "cpu_latency": latency_note,
            "note": "tick_us is wall time (perf_counter); tick_cpu_us the loop thread's own CPU time over the "
                    "same pass (thread_time): the difference is what the machine's other threads and jobs took",
            "load_avg_1min_before": l0, "machine": _machine()}


def bench_sim(args) -> dict:
    """One 100 s scenario at 1 kHz (plant + estimator + observer + controller + allocation), run
    3 times (once with --quick): the compiled loop's wall time and its CPU time (the thread's own
    time: on a shared machine the wall time also holds what the other jobs took of the core, the
    CPU time is what a step costs).  Goal of issue 13: <= 8 us per step."""
    from liva_fsw.sim.runner import simulate
    dur = 20.0 if args.quick else 100.0
    simulate("tracking", "hybrid", duration_s=1.0)          # load the compiled kernels
    out = {"load_avg_1min_before": round(os.getloadavg()[0], 2)}
    for sc in SCENARIOS:
        walls, cpus = [], []
        for _ in range(1 if args.quick else 3):
            r = simulate(sc, "hybrid", duration_s=dur)
            walls.append(r.wall_s)
            cpus.append(r.cpu_s)
        w, c = float(np.median(walls)), float(np.median(cpus))
        steps = dur * 1000
        out[sc] = {"simulated_s": dur, "rate_hz": 1000, "controller": "hybrid", "wall_s_median": round(w, 3),
                   "wall_s_all": [round(x, 3) for x in walls], "x_real_time": round(dur / w, 1),
                   "us_per_step": round(w / steps * 1e6, 2),
                   "cpu_us_per_step": round(c / steps * 1e6, 2),
                   "cpu_us_per_step_all": [round(x / steps * 1e6, 2) for x in cpus],
                   "cpu_share_of_wall": round(c / w, 2) if w > 0 else None}
    out["machine"] = _machine()
    return out


def _paced_step(pipe, ref, rng, n: int) -> dict:
    """The same call, paced at 1 kHz by the daemon's own wait (RealClock.wait_until: absolute sleep,
    then a 100 us spin) instead of back to back: what a sleep between ticks costs the next tick on
    this machine (cold caches and CPU state after the sleep)."""
    from liva_fsw.app.daemon.clock import RealClock
    clock = RealClock()
    ts = np.empty(n)
    t_next = clock.now()
    for k in range(n + 500):
        t_next += 1e-3
        clock.wait_until(t_next)
        t = 100.0 + k * 1e-3
        r = ref.eval(t)
        eta = r[0] + rng.normal(0, 0.01, 6)
        att, pos = eta[3:].copy(), eta[:3].copy()
        t0 = time.perf_counter()
        o = pipe.step(t, 1e-3, r, t, att, t, pos)
        pipe.defer_applied_pwm(t, o.pwm_us)
        t1 = time.perf_counter()
        if k >= 500:
            ts[k - 500] = t1 - t0
    ts *= 1e6
    return {"ticks": n, "what": "hybrid_daemon_step, paced at 1 kHz (sleeping between calls)",
            "median_us": round(float(np.median(ts)), 2), "p99_us": round(float(np.percentile(ts, 99)), 2),
            "max_us": round(float(ts.max()), 1)}


def _vehicle_step(v, ref, rng, n: int) -> dict:
    """The daemon's step on the vehicle: the vehicle gains with the thrusters' model behind F_hat
    and the dead-time predictor (liva_fsw.core.thrust_response), PWM recorded at 50 Hz."""
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.core.pipeline import ControlPipeline
    g = load_gains("hybrid", scenario="vehicle")
    for ax in ("x", "y", "z", "phi", "theta", "psi"):
        if g.get(ax, "predict_s") == 0.0:
            g.set(ax, predict_s=0.114)
    pipe = ControlPipeline(v, g, "hybrid", 1e-3)
    pipe.set_thrust_model(v.thrusters.dynamics, 0.004)
    return _timed_steps(pipe, ref, rng, n, record_every=20,
                        what="ControlPipeline.step (+ defer_applied_pwm every 20th), vehicle gains, "
                             "thrust model and predictor on")


def _timed_steps(pipe, ref, rng, n: int, *, record_every: int, what: str) -> dict:
    """The daemon's path timed per tick: samples and tick in one compiled call
    (``ControlPipeline.step``), the applied PWM read back every ``record_every``-th tick (as the
    daemon's Output does: held by ``defer_applied_pwm``, done in the next step's call)."""
    pwm_to = pipe.defer_applied_pwm
    ts = np.empty(n)
    for k in range(n + 2000):
        t = k * 1e-3
        r = ref.eval(t)
        eta = r[0] + rng.normal(0, 0.01, 6)
        att, pos = eta[3:].copy(), eta[:3].copy()
        t0 = time.perf_counter()
        o = pipe.step(t, 1e-3, r, t, att, t, pos)
        if k % record_every == 0:
            pwm_to(t, o.pwm_us)
        t1 = time.perf_counter()
        if k >= 2000:
            ts[k - 2000] = t1 - t0
    ts *= 1e6
    return {"ticks": n, "what": what, "median_us": round(float(np.median(ts)), 2),
            "p99_us": round(float(np.percentile(ts, 99)), 2), "max_us": round(float(ts.max()), 1)}


def bench_tick(args) -> dict:
    """One control tick called from Python the way the daemon calls it: push the newest samples,
    estimate, six SISO laws, observer, allocation, PWM map."""
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.core.pipeline import ControlPipeline
    from liva_fsw.core.trajectory import r1
    from liva_fsw.core.vehicle import load_vehicle
    v = load_vehicle()
    ref = r1()
    out = {}
    for kind in ("hybrid", "pid"):
        pipe = ControlPipeline(v, load_gains(kind), kind, 1e-3)
        n = 5000 if args.quick else 30000
        rng = np.random.default_rng(0)
        ts = np.empty(n)
        for k in range(n + 2000):
            t = k * 1e-3
            r = ref.eval(t)
            eta = r[0] + rng.normal(0, 0.01, 6)
            t0 = time.perf_counter()
            pipe.push_position(t, eta[:3])
            pipe.push_attitude(t, eta[3:])
            pipe.tick(t, r, dt=1e-3)
            t1 = time.perf_counter()
            if k >= 2000:
                ts[k - 2000] = t1 - t0
        ts *= 1e6
        out[kind] = {"ticks": n, "median_us": round(float(np.median(ts)), 2),
                     "p99_us": round(float(np.percentile(ts, 99)), 2), "max_us": round(float(ts.max()), 1)}
        if hasattr(pipe, "step"):
            # the daemon's path: samples and tick in one compiled call, the applied PWM read back in one
            pipe = ControlPipeline(v, load_gains(kind), kind, 1e-3)
            out[f"{kind}_daemon_step"] = _timed_steps(pipe, ref, rng, n, record_every=1,
                                                      what="ControlPipeline.step + defer_applied_pwm")
            if kind == "hybrid":
                out["hybrid_daemon_step_paced_1kHz"] = _paced_step(pipe, ref, rng, 2000 if args.quick else 5000)
    out["hybrid_vehicle_daemon_step"] = _vehicle_step(v, ref, rng, 5000 if args.quick else 30000)
    out["machine"] = _machine()
    return out


def bench_tune(args) -> dict:
    """Speed of one robust tuning run (``liva-fsw tune``: CMA-ES over 4 noise seeds x 2 model
    draws of the worst case, hybrid), in simulated seconds per wall second: on the embedded
    2-worker LocalCluster (both cores), and on a 2-worker cluster of separate ``dask scheduler`` /
    ``dask worker`` processes reached with ``--scheduler``.  Beside it, one simulation in this
    process (the ceiling per core)."""
    import json

    from liva_fsw.app.engine import ProcessCluster
    from liva_fsw.sim.runner import simulate
    dur, gens, pop = (5.0, 1, 4) if args.quick else (20.0, 2, 8)
    simulate("worst-case", "hybrid", duration_s=1.0)            # load the compiled kernels
    one = simulate("worst-case", "hybrid", duration_s=dur, seed=101)
    out = {"problem": {"scenario": "worst-case", "controller": "hybrid", "seeds": "101-104",
                       "param_seeds": "1001-1002", "duration_s": dur, "generations": gens, "popsize": pop,
                       "runs": 8 * (1 + gens * pop)},
           "one_process_simulated_s_per_wall_s": round(dur / one.wall_s, 2), "machine_before": _machine()}

    def tune(extra, d):
        summ = os.path.join(d, "summary.json")
        cmd = [sys.executable, "-m", "liva_fsw", "tune", "--scenario", "worst-case", "--controller", "hybrid",
               "--seeds", "101-104", "--param-seeds", "1001-1002", "--duration", f"{dur:g}", "--generations",
               str(gens), "--popsize", str(pop), "--no-report", "--quiet", "--summary", summ,
               "-o", os.path.join(d, "g.toml"), *extra]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            return {"command": " ".join(cmd[2:]), "exit": p.returncode, "stderr": p.stderr[-2000:]}
        sm = json.loads(open(summ).read())
        return {"command": " ".join(cmd[2:]), "exit": 0, "runs": sm["runs"], "simulated_s": sm["simulated_s"],
                "tuner_wall_s": sm["wall_s"], "process_wall_s": round(wall, 2),
                "simulated_s_per_wall_s": sm["simulated_s_per_wall_s"],
                "simulated_s_per_process_wall_s": round(sm["simulated_s"] / wall, 2),
                "workers": len(sm["workers"]), "J": [sm["J_start"], sm["J_best"]]}

    with tempfile.TemporaryDirectory() as d:
        out["local_cluster_2_workers"] = tune(["--workers", "2"], d)
        with ProcessCluster(2, os.path.join(d, "dask")) as cl:
            cl.wait_for_workers()
            out["process_cluster_2_workers"] = dict(tune(["--scheduler", cl.address], d),
                                                    scheduler=cl.address)
    out["machine_after"] = _machine()
    return out


def bench_estimator(args) -> dict:
    """Effect of the derivative estimator: RMS error of y_ddot under the worst case's position
    noise (sigma 0.1/3 m at 1 kHz) on y = 2 sin(0.288 t), for second differences and for the
    least-squares window at several lengths; and the closed loop (worst case, i-PID, 30 s) with
    a 0.05 s and a 0.5 s position window."""
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.core.estimator import DerivativeEstimator
    from liva_fsw.sim.runner import simulate
    rng = np.random.default_rng(0)
    dt = 1e-3
    t = np.arange(20000) * dt
    w = 0.288
    y_true = 2 * np.sin(w * t)
    ydd_true = -2 * w * w * np.sin(w * t)
    y = y_true + np.clip(rng.normal(0, 0.1 / 3, t.size), -0.1, 0.1)
    fd = (y[2:] - 2 * y[1:-1] + y[:-2]) / dt ** 2
    out = {"signal": "2 sin(0.288 t), noise sigma 0.0333 m clipped at 0.1 m, 1 kHz",
           "second_difference_rms_m_s2": float(np.sqrt(np.mean((fd - ydd_true[1:-1]) ** 2)))}
    for win in (0.05, 0.2, 0.5, 1.0):
        est = DerivativeEstimator(win, win)
        errs = []
        for k, tk in enumerate(t):
            est.push(0, tk, [y[k], 0.0, 0.0])
            if tk > 1.5:
                errs.append(est.estimate(0, tk)[2][0] - ydd_true[k])
        out[f"least_squares_window_{win:g}s_rms_m_s2"] = float(np.sqrt(np.mean(np.square(errs))))
    dur = 10.0 if args.quick else 30.0
    loop = {}
    for win in (0.05, 0.5):
        g = load_gains("ipid", scenario="worst-case")
        g.window_position_s = win
        r = simulate("worst-case", "ipid", gains=g, duration_s=dur)
        loop[f"window_{win:g}s"] = {"status": r.status, "iae_xyz": [round(r.metrics["iae"][a], 3) for a in "xyz"],
                                   "ivci": round(r.metrics["ivci"], 1)}
    out[f"closed_loop_worst_case_ipid_{dur:g}s"] = loop
    return out
