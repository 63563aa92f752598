"""``liva-fsw bench pose``: accuracy and speed of the camera pose mapper on rendered frames.

Accuracy: the simulated camera renders the shipped pool map (floor grid 1.1 m below the pool-frame
origin) from the true pose along the paper's r1 trajectory,
x_d = 2 sin(0.096 t) + 2 sin(0.288 t), y_d = 2 sin(0.048 t) + 2 sin(0.144 t), z_d = -0.1 t,
attitude 0, for t in [0, 20] s: the camera (0.10 m below the body origin) climbs from 1.0 m to
3.0 m above the markers.  (r1 runs 100 s and climbs 10 m; past 20 s it leaves the 1-3 m band that
a 640x480 down-looking camera and 0.20 m markers are specified for, and leaves a 4 m pool.)
A second run, ``r1_wobble``, adds +-5 deg roll/pitch oscillation and r2's yaw psi_d = sin(0.016 pi t).

Speed: detection + pose on pre-rendered frames, one OpenCV thread, at 640x480, 1280x720 and
320x240 (the SITL camera's sensor mode).  Render cost (``render_*``): what the simulated camera
spends per frame along r1-pool, in process and through the SITL twin's render process.
"""
from __future__ import annotations

import math
import time

import numpy as np

from liva_fsw.core.kinematics import wrap_pi


def r1(t: float) -> np.ndarray:
    """The paper's r1 reference (§4.1)."""
    return np.array([2 * math.sin(0.096 * t) + 2 * math.sin(0.288 * t),
                     2 * math.sin(0.048 * t) + 2 * math.sin(0.144 * t),
                     -0.1 * t, 0.0, 0.0, 0.0])


def r1_wobble(t: float) -> np.ndarray:
    e = r1(t)
    e[3] = math.radians(5.0) * math.sin(0.7 * t)
    e[4] = math.radians(5.0) * math.sin(0.5 * t + 1.0)
    e[5] = math.sin(0.016 * math.pi * t)
    return e


def _angle_err(a, b) -> np.ndarray:
    return wrap_pi(np.asarray(a) - np.asarray(b))


def accuracy(true_pose, *, duration_s: float = 20.0, fps: float = 15.0, camera=None, pool_map=None,
             seed: int = 1, solver_camera=None, solver=None) -> dict:
    """Fly ``true_pose`` past the simulated camera and compare every fix with the truth.
    ``solver_camera``: the camera model the mapper believes (default: the one that renders)."""
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.pool_map import load_map
    from liva_fsw.drivers.pose_solver import MarkerPoseSolver
    from liva_fsw.sim.pool_camera import SimCamera, SimCameraConfig
    camera = camera or load_camera()
    pool_map = pool_map or load_map()
    cam = SimCamera(camera, pool_map, true_pose, SimCameraConfig(fps=fps, realtime=False, seed=seed), t0=0.0)
    cam.open()
    solver = solver or MarkerPoseSolver(solver_camera or camera, pool_map)
    n = int(duration_s * fps)
    cpu = []
    pos_err, att_err, ranges, reasons, sig = [], [], [], {}, []
    blackouts = 0
    for _ in range(n):
        f = cam.read()
        c0 = time.thread_time()
        res = solver.solve(f)
        cpu.append(time.thread_time() - c0)
        blackouts += bool(f.info.get("blackout"))
        if res.fix is None:
            key = res.reason.split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
            continue
        pos_err.append(res.fix.xyz - f.truth[:3])
        att_err.append(_angle_err(res.fix.euler, f.truth[3:]))
        ranges.append(res.fix.quality["range_m"])
        sig.append(res.fix.quality["sigma_xyz_m"])
    cam.close()
    out: dict = {"frames": n, "fixes": len(pos_err), "fix_share": len(pos_err) / max(n, 1),
                 "blackout_frames": blackouts, "no_fix_reasons": reasons,
                 "solve_fps_cpu": float(1.0 / max(np.mean(cpu), 1e-9))}
    if pos_err:
        E = np.array(pos_err)
        e = np.linalg.norm(E, axis=1)
        A = np.degrees(np.array(att_err))
        rg = np.array(ranges)
        out.update({
            "pos_rms_m": float(np.sqrt(np.mean(e ** 2))),
            "pos_p99_m": float(np.percentile(e, 99)),
            "pos_max_m": float(e.max()),
            "pos_rms_xyz_m": np.sqrt(np.mean(E ** 2, axis=0)).tolist(),
            "fixes_over_10cm": int((e > 0.10).sum()),
            "att_rms_deg": np.sqrt(np.mean(A ** 2, axis=0)).tolist(),
            "att_max_deg": float(np.abs(A).max()),
            "range_m": [float(rg.min()), float(rg.max())],
            "mean_reported_sigma_xyz_m": np.mean(np.array(sig), axis=0).tolist(),
            "by_range": {},
        })
        for lo, hi in ((1.0, 1.5), (1.5, 2.0), (2.0, 2.5), (2.5, 3.2)):
            sel = (rg >= lo) & (rg < hi)
            if sel.any():
                out["by_range"][f"{lo:g}-{hi:g} m"] = {"fixes": int(sel.sum()),
                                                        "pos_rms_m": float(np.sqrt(np.mean(e[sel] ** 2))),
                                                        "pos_max_m": float(e[sel].max())}
    return out


def mosaic_accuracy(*, fps: float = 5.0, res_m: float = 0.002) -> dict:
    """r1 over a synthetic floor mosaic (no markers): the feature-map solver."""
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.feature_map import FeatureMapSolver, make_mosaic, synthetic_floor
    t0 = time.perf_counter()
    mos = make_mosaic(synthetic_floor((8.0, 7.0), res_m, seed=5), res_m, (-3.0, -2.5), 1.1, -2.9, "<synthetic 8 m x 7 m>")
    cam = load_camera()
    solver = FeatureMapSolver(cam, mos)
    build = time.perf_counter() - t0
    out = accuracy(r1, fps=fps, camera=cam, pool_map=mos, solver=solver)
    out["mosaic"] = {"size_m": [8.0, 7.0], "metres_per_px": res_m, "map_features": int(len(solver.map_xyz)),
                     "build_s": build}
    return out


def calibrated_accuracy(*, fps: float = 15.0, n_views: int = 20) -> dict:
    """r1 with the mapper using a camera model CALIBRATED (``liva_fsw.calib.intrinsics``) from rendered ChArUco
    views, while the frames are rendered with the true model: the calibration error's share."""
    import dataclasses
    from liva_fsw.calib.intrinsics import calibrate_charuco
    from liva_fsw.sim.pool_camera import charuco_views
    from liva_fsw.drivers.camera_model import load_camera
    truth = load_camera()
    res = calibrate_charuco(charuco_views(truth, n=n_views), min_views=12)
    cal = dataclasses.replace(truth, K=res.K, dist=res.dist, rms_px=res.rms_px)
    out = accuracy(r1, fps=fps, solver_camera=cal)
    out["calibration"] = {"views": len(res.views_used), "rms_px": res.rms_px,
                          "fx_fy_cx_cy_px": [res.K[0, 0], res.K[1, 1], res.K[0, 2], res.K[1, 2]],
                          "true_fx_fy_cx_cy_px": [truth.K[0, 0], truth.K[1, 1], truth.K[0, 2], truth.K[1, 2]],
                          "dist": res.dist.tolist(), "true_dist": truth.dist.tolist()}
    return out


def speed(width: int, height: int, *, n_frames: int = 40, repeats: int = 3) -> dict:
    """Frames per second of detection + pose (one OpenCV thread) on rendered r1 frames."""
    import cv2
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.pool_map import load_map
    from liva_fsw.drivers.pose_solver import MarkerPoseSolver
    from liva_fsw.sim.pool_camera import SimCamera, SimCameraConfig
    cv2.setNumThreads(1)
    camera = load_camera().scaled(width, height)
    pool_map = load_map()
    cam = SimCamera(camera, pool_map, r1, SimCameraConfig(fps=n_frames / 20.0, realtime=False, blackout_prob=0.0), t0=0.0)
    cam.open()
    frames = [cam.read() for _ in range(n_frames)]
    cam.close()
    solver = MarkerPoseSolver(camera, pool_map)
    times, cpu, fixes = [], [], 0
    for _ in range(repeats):
        solver.reset_track()
        for f in frames:
            t0, c0 = time.perf_counter(), time.thread_time()
            r = solver.solve(f)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            fixes += r.fix is not None
    t, c = np.array(times), np.array(cpu)
    # wall-clock figures suffer from other processes on a shared machine; the thread's CPU time is
    # what one core spends per frame
    return {"resolution": f"{width}x{height}", "frames": len(t), "fps_wall": float(1.0 / t.mean()),
            "fps_cpu": float(1.0 / c.mean()), "ms_wall_mean": float(t.mean() * 1e3),
            "ms_cpu_mean": float(c.mean() * 1e3), "ms_cpu_p99": float(np.percentile(c, 99) * 1e3),
            "fix_share": fixes / len(t)}


def render_speed(width: int, height: int, *, n_frames: int = 40, process: bool = True) -> dict:
    """What one simulated camera frame costs to render (the SITL camera twin's share, not the
    flight code's) along r1-pool (the pool-sized r1 that ``liva-fsw sitl --camera`` flies), in this
    process (thread CPU time) and, with ``process``, through the twin's render process
    (:class:`liva_fsw.sim.pool_camera.RenderProcess`: the round trip the pose mapper's worker
    waits for, and the child's CPU per frame)."""
    import cv2
    from liva_fsw.core.trajectory import r1_pool
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.pool_map import load_map
    from liva_fsw.sim.pool_camera import RenderProcess, SimCamera, SimCameraConfig
    cv2.setNumThreads(1)
    ref = r1_pool()
    camera = load_camera().scaled(width, height)
    pool_map = load_map()
    ts = np.linspace(0.0, 100.0, n_frames)
    poses = [np.asarray(ref.eval(float(t))[0], float) for t in ts]
    rates = [np.asarray(ref.eval(float(t))[1], float) for t in ts]
    cam = SimCamera(camera, pool_map, lambda t: pose[0] + pose[1] * (t - pose[2]), SimCameraConfig(realtime=False), t0=0.0)
    pose = [poses[0], rates[0], 0.0]
    cam.open()
    cam.frame_at(0.0)                                    # first touch of the buffers
    cpu, wall = [], []
    for t, e, r in zip(ts, poses, rates):
        pose[:] = [e, r, float(t)]
        w0, c0 = time.perf_counter(), time.thread_time()
        cam.frame_at(float(t))
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - w0)
    cam.close()
    out = {"resolution": f"{width}x{height}", "frames": n_frames, "trajectory": "r1-pool, t in [0, 100] s",
           "in_process_ms_cpu_mean": float(np.mean(cpu) * 1e3), "in_process_ms_cpu_p99": float(np.percentile(cpu, 99) * 1e3),
           "in_process_ms_wall_mean": float(np.mean(wall) * 1e3)}
    if process:
        rp = RenderProcess(camera, pool_map, SimCameraConfig(realtime=False))
        w0 = time.perf_counter()
        rp.start()
        start_s = time.perf_counter() - w0
        try:
            rt, ccpu = [], []
            for k, (t, e, r) in enumerate(zip(ts, poses, rates)):
                w0 = time.perf_counter()
                f = rp.render(float(t), e, r, k)
                rt.append(time.perf_counter() - w0)
                ccpu.append(f.info["render_cpu_s"])
        finally:
            rp.close()
        out.update({"render_process_start_s": start_s,
                    "render_process_ms_round_trip_mean": float(np.mean(rt) * 1e3),
                    "render_process_ms_round_trip_p99": float(np.percentile(rt, 99) * 1e3),
                    "render_process_ms_child_cpu_mean": float(np.mean(ccpu) * 1e3)})
    return out


def bench_pose(args) -> dict:
    """Benchmark entry point (``liva-fsw bench pose [--quick]``)."""
    import cv2
    cv2.setNumThreads(1)
    quick = bool(getattr(args, "quick", False))
    fps = 5.0 if quick else 15.0
    import os
    out = {"setup": {"load_average_1min": os.getloadavg()[0], "camera": "liva_fsw/data/camera.toml (640x480, fx 520 px)",
                     "map": "liva_fsw/data/pool_map.toml (DICT_4X4_1000, 0.20 m markers 0.35 m apart, floor z = 1.1 m)",
                     "trajectory": "r1 for t in [0, 20] s (camera 1.0 -> 3.0 m above the floor)",
                     "frame_rate_hz": fps, "opencv": cv2.__version__, "opencv_threads": 1}}
    out["r1"] = accuracy(r1, fps=fps)
    out["r1_wobble"] = accuracy(r1_wobble, fps=fps, seed=2)
    out["r1_calibrated"] = calibrated_accuracy(fps=fps)
    out["r1_mosaic"] = mosaic_accuracy(fps=2.0 if quick else 5.0)
    out["speed_640x480"] = speed(640, 480, n_frames=20 if quick else 40, repeats=1 if quick else 3)
    out["speed_1280x720"] = speed(1280, 720, n_frames=10 if quick else 40, repeats=1 if quick else 2)
    # the SITL camera twin (daemon_sitl_camera.toml: 320x240, 15 fps): solve and render cost
    out["speed_320x240"] = speed(320, 240, n_frames=20 if quick else 40, repeats=1 if quick else 3)
    for w, h in ((640, 480), (320, 240)):
        out[f"render_{w}x{h}"] = render_speed(w, h, n_frames=10 if quick else 40)
    out["setup"]["load_average_1min_end"] = os.getloadavg()[0]
    return out


# ----------------------------------------------------------------------------------------------
# Closed loop: r1 flown with the mapper supplying x, y, z
# ----------------------------------------------------------------------------------------------

class _History:
    """The plant's true pose over time, for the simulated camera's ``true_pose(t)`` (the exposure
    reaches a few ms past the newest sample: extrapolated at the newest rate)."""

    def __init__(self, n: int):
        self.t = np.zeros(n)
        self.eta = np.zeros((n, 6))
        self.k = 0

    def add(self, t: float, eta: np.ndarray) -> None:
        self.t[self.k] = t
        self.eta[self.k] = eta
        self.k += 1

    def __call__(self, t: float) -> np.ndarray:
        k = self.k
        if k == 0:
            raise ValueError("no pose recorded yet")
        if t >= self.t[k - 1]:
            if k < 2:
                return self.eta[0].copy()
            rate = (self.eta[k - 1] - self.eta[k - 2]) / (self.t[k - 1] - self.t[k - 2])
            return self.eta[k - 1] + rate * (t - self.t[k - 1])
        return np.array([np.interp(t, self.t[:k], self.eta[:k, i]) for i in range(6)])


def fly_r1(*, duration_s: float = 20.0, position: str = "mapper", fps: float = 15.0, latency_s: float = 0.06,
           controller: str = "hybrid", seed: int = 1, window_position_s: float | None = None) -> dict:
    """Fly r1 on the simulated plant with the controller pipeline at 1 kHz.  Attitude comes from
    the plant (the IMU's job); x, y, z come from the pose mapper on rendered frames (captured at
    ``fps``, delivered ``latency_s`` later, pushed with their capture stamps) or, with
    ``position="truth"``, from the simulator at every tick (the reference run).

    ``window_position_s`` overrides the gains file's position window of the derivative estimator:
    its 0.05 s default holds at most one 15 Hz camera fix, and a quadratic fit needs several."""
    from liva_fsw.core import metrics as M
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.core.pipeline import ControlPipeline
    from liva_fsw.sim.pool_camera import SimCamera, SimCameraConfig
    from liva_fsw.sim.plant import Plant
    from liva_fsw.sim.scenarios import load_scenario, realise
    from liva_fsw.core.trajectory import r1 as r1_ref
    from liva_fsw.core.vehicle import load_vehicle
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.pool_map import load_map
    from liva_fsw.drivers.pose_solver import MarkerPoseSolver

    vehicle = load_vehicle()
    gains = load_gains(controller, scenario="tracking")
    ref = r1_ref()
    sc = load_scenario("tracking")
    rl = realise(sc, vehicle.params, vehicle.thruster_names, ref.eval(0.0)[0], seed=seed, duration_s=duration_s)
    dt = rl.dt
    pipe = ControlPipeline(vehicle, gains, controller, dt)
    pipe.vehicle.allocator.set_capacity(np.ones(6))
    if window_position_s is not None:
        pipe.win[0] = float(window_position_s)
    plant = Plant(vehicle, rl.plant_params, eta0=rl.eta0)
    n = rl.n
    hist = _History(n + 1)
    camera, pool_map = load_camera(), load_map()
    cam = SimCamera(camera, pool_map, hist, SimCameraConfig(fps=fps, latency_s=latency_s, realtime=False, seed=seed),
                    t0=0.0)
    cam.open()
    solver = MarkerPoseSolver(camera, pool_map)
    next_capture, pending = 0.0, []
    n_frames = n_fixes = 0
    fix_err, reasons = [], {}
    log_eta, log_ref, log_u = np.zeros((n, 6)), np.zeros((n, 6)), np.zeros((n, 6))
    wall0 = time.perf_counter()
    status = "ok"
    for k in range(n):
        t = k * dt
        hist.add(t, plant.eta)
        if position == "mapper":
            if t >= next_capture - 1e-12:
                f = cam.frame_at(next_capture, n_frames)
                res = solver.solve(f)
                n_frames += 1
                pending.append((next_capture + latency_s, res))
                next_capture += 1.0 / fps
            while pending and pending[0][0] <= t + 1e-12:
                _, res = pending.pop(0)
                if res.fix is None:
                    key = res.reason.split(":")[0]
                    reasons[key] = reasons.get(key, 0) + 1
                else:
                    n_fixes += 1
                    fix_err.append(np.linalg.norm(res.fix.xyz - hist(res.fix.t)[:3]))
                    pipe.push_position(res.fix.t, res.fix.xyz)
        else:
            pipe.push_position(t, plant.eta[:3])
        pipe.push_attitude(t, plant.eta[3:])
        r = ref.eval(t)
        out = pipe.tick(t, r)
        plant.current_ned = rl.current_ned[k]
        plant.step(dt, out.pwm_us if out.ok else np.full(6, vehicle.thrusters.pwm_neutral_us))
        log_eta[k], log_ref[k] = plant.eta, r[0]
        log_u[k] = out.thrust_n / vehicle.allocator.K_T.diagonal() if vehicle.allocator.K_T.ndim == 2 \
            else out.thrust_n / vehicle.allocator.K_T
        if not np.all(np.isfinite(plant.eta)) or np.linalg.norm(plant.eta[:3] - r[0][:3]) > 20.0:
            status = "diverged"
            n = k + 1
            break
    cam.close()
    tt = np.arange(n) * dt
    e = log_eta[:n] - log_ref[:n]
    e[:, 3:] = wrap_pi(e[:, 3:])
    out = {"position_source": position, "controller": controller, "duration_s": n * dt, "status": status,
           "window_position_s": float(pipe.win[0]),
           "wall_s": time.perf_counter() - wall0,
           "tracking_rms_xyz_m": np.sqrt(np.mean(e[:, :3] ** 2, axis=0)).tolist(),
           "tracking_max_xyz_m": np.abs(e[:, :3]).max(axis=0).tolist(),
           "paper_metrics": M.paper_metrics(tt, log_eta[:n], log_ref[:n], log_u[:n])}
    if position == "mapper":
        fe = np.array(fix_err) if fix_err else np.zeros(1)
        out.update({"camera_fps": fps, "camera_latency_s": latency_s, "frames": n_frames, "fixes": n_fixes,
                    "fix_share": n_fixes / max(n_frames, 1), "fix_err_rms_m": float(np.sqrt(np.mean(fe ** 2))),
                    "fix_err_max_m": float(fe.max()), "no_fix_reasons": reasons})
    return out


def bench_pose_loop(args) -> dict:
    """``liva-fsw bench pose_loop``: r1 (first 20 s, 10 s with --quick) flown with the hybrid
    controller, x, y, z from the camera pose mapper, beside the same run on the simulator's position."""
    import cv2
    cv2.setNumThreads(1)
    dur = 10.0 if getattr(args, "quick", False) else 20.0
    return {"truth_position": fly_r1(duration_s=dur, position="truth"),
            "mapper_position_gains_window": fly_r1(duration_s=dur, position="mapper"),
            "mapper_position": fly_r1(duration_s=dur, position="mapper", window_position_s=0.4)}
