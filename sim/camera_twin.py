"""The camera pose mapper inside the simulated world (role ``position``, name ``camera-sim``).

Frames are rendered (:mod:`liva_fsw.sim.pool_camera`) from the simulated vehicle's true pose and
solved by the real driver (:class:`liva_fsw.drivers.pose_mapper.PoseMapper`), so the daemon takes
x, y, z from the mapper instead of from the simulator.

Timing.  The world calls ``_sample_now(t, world)`` after every physics step: at each capture
instant (``fps``) the true pose and velocity are queued (cheap, under the world's lock) and the
worker thread renders and solves the frame; its fix, stamped at capture, becomes visible
``latency_s`` after the capture or when the worker has finished it, whichever is later.
``latest()`` only publishes the results whose delivery instant has passed: it never waits.  With
``lockstep`` (the world's fast clock, where simulated time runs as fast as the computer can) it is
simulated time that waits instead: the world's step to t does not return before the worker has
finished every frame due by t, so a fix is visible at the same simulated instant on any machine.

In real time nothing waits, as with a real camera: a capture that finds the worker busy waits
for it, a newer capture replaces it (the camera's "latest frame" mode: ``dropped`` counts them),
so a slow machine delivers fewer fixes, later, but never an ever older backlog.  Rendering
(~50 ms of CPU a 640x480 frame) then runs in a process of its own (``render_process``, default
on in real time: :class:`~liva_fsw.sim.pool_camera.RenderProcess`), so it neither holds the
flight process's GIL nor stalls the 1 kHz loop -- a real camera's exposure costs the flight
computer nothing either; the pose mapper's solve, the real part, runs in the flight process as on
the vehicle.  ``resolution_px = [w, h]`` renders and solves at a sensor mode of another size (the
camera file's intrinsics scaled consistently, :meth:`CameraModel.scaled`).  ``stats()`` has what
it achieved: fix rate, capture -> fix latency, render and solve cost per frame.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import ClassVar

import numpy as np

from liva_fsw.core.config import Section
from liva_fsw.core.kinematics import J
from liva_fsw.core.ports import DriverError, PositionFix, options_section
from liva_fsw.drivers.frames import FrameSource
from liva_fsw.drivers.pose_mapper import PoseMapper
from liva_fsw.sim.pool_camera import RenderProcess, SimCameraConfig, open_sim_source

EPS_S = 1e-12             # simulated-time comparisons
WORKER_WAIT_S = 5.0       # lockstep: longest wall-clock wait for a due frame (a stuck worker does not hang the run)


class SimWorldPoseMapper(PoseMapper):
    """The pose mapper on rendered frames of the simulated world.

    Options: ``fps`` (15), ``latency_s`` (0.06), the ``SimCameraConfig`` fields under ``camera``
    (``{blackout_prob = 0.02, ...}``), ``lockstep`` (default: true on the world's fast clock),
    ``render_process`` (default: true when not in lockstep), ``resolution_px`` ([w, h]; default:
    the camera file's), plus every ``camera`` driver option (``camera_file``, ``map_file``,
    ``min_markers``, ...).  The world comes from the simulated backend (``world=``;
    ``options["world"]`` is accepted too).
    """

    needs_world: ClassVar[bool] = True

    def __init__(self, options: dict | None = None, *, clock=None, world=None):
        o = dict(options or {})
        opt_world = o.pop("world", None)
        world = world if world is not None else opt_world
        if world is None or not hasattr(world, "plant") or not hasattr(world, "attach"):
            raise DriverError("camera-sim position: needs options['world'] (or world=) = the simulator's SimWorld "
                              "(run with --sim)")
        self.world = world
        s = options_section(o, self.role)
        file = s.file
        fps = s.number("fps", 15.0, lo=0.5, hi=240.0)
        latency = s.number("latency_s", 0.06, lo=0.0, hi=2.0)
        cam_opts = o.pop("camera", {})
        if not isinstance(cam_opts, dict):
            s.fail("camera", cam_opts, "a table of simulated-camera settings")
        self.lockstep = s.boolean("lockstep", getattr(world, "clock_kind", "fast") == "fast")
        self.use_render_process = s.boolean("render_process", not self.lockstep)
        camera = None
        if s.has("resolution_px"):
            wh = s.vector("resolution_px", 2, lo=16, hi=8192)
            if np.any(wh != np.round(wh)):
                s.fail("resolution_px", o.get("resolution_px"), "[width, height] in whole pixels")
            from liva_fsw.drivers.camera_model import load_camera
            if "camera_file" in o and not isinstance(o["camera_file"], (str, Path)):
                s.fail("camera_file", o["camera_file"], "a file path")
            camera = load_camera(o.get("camera_file")).scaled(int(wh[0]), int(wh[1]))
        for key in ("fps", "latency_s", "lockstep", "render_process", "resolution_px"):
            o.pop(key, None)
        spec = {"kind": "sim", **cam_opts, "fps": fps, "latency_s": latency, "realtime": False}
        self._cfg = SimCameraConfig.from_section(Section(spec, file, s._key("camera") + ".", s.error))
        self._pose_now = (0.0, np.zeros(6), np.zeros(6))
        super().__init__({**o, "source": spec}, clock=clock or world.now, camera=camera)
        self._renderer: RenderProcess | None = None
        self._captures = 0
        self._dropped = 0
        self._latency: deque = deque(maxlen=100000)     # capture -> fix visible [s], per solved frame
        self._render_cpu = self._render_wall = 0.0
        self._solve_cpu = 0.0
        self._rendered = 0
        self._t_first = self._t_last = None
        self._last_capture_eta: np.ndarray | None = None
        # frames: (t_capture, eta, eta_dot, epoch) waiting for the worker; results:
        # (t_deliver, SolveResult) waiting for their latency
        self._queue: deque = deque()
        self._done: list = []
        self._cv = threading.Condition()
        self._next_capture = -math.inf
        self._busy = 0
        self._busy_deliver = math.inf   # delivery instant of the frame being solved
        self._epoch = 0                 # +1 when the vehicle is moved: older frames give no fix
        self._solved_epoch = 0          # the epoch of the solver's track

    def _make_source(self, o: dict, file, true_pose, clock) -> FrameSource:
        return open_sim_source(o["source"], file=file, camera=self.camera, pool_map=self.pool_map,
                               true_pose=self._true_pose, clock=clock)

    # -- the world's side -------------------------------------------------------------------------
    def _sample_now(self, t: float, world) -> None:
        if not self.is_open:
            return
        if t + EPS_S >= self._next_capture:
            period = 1.0 / self._cfg.fps
            self._next_capture = max(self._next_capture + period, t) if math.isfinite(self._next_capture) else t + period
            eta = np.array(world.plant.eta, float)
            eta_dot = J(eta) @ np.array(world.plant.nu, float)
            with self._cv:
                if not self.lockstep and self._queue:
                    # real time: the newest capture replaces one the busy worker has not begun
                    self._dropped += len(self._queue)
                    self._queue.clear()
                self._queue.append((t, eta, eta_dot, self._epoch))
                self._last_capture_eta = eta
                self._captures += 1
                self._cv.notify_all()
        if self.lockstep:
            self._hold_time_until_due(t)

    def _hold_time_until_due(self, t: float) -> None:
        """Lockstep: simulated time may not pass a frame's delivery instant before the worker has
        finished it (up to ``WORKER_WAIT_S`` of wall-clock time)."""
        with self._cv:
            end = time.monotonic() + WORKER_WAIT_S
            while self._due_unfinished(t) and not self._stop.is_set():
                left = end - time.monotonic()
                if left <= 0:
                    return
                self._cv.wait(min(left, 0.05))

    def _due_unfinished(self, t: float) -> bool:
        """A frame due by t is queued or being solved (caller holds ``_cv``)."""
        if self._busy:
            return self._busy_deliver <= t + EPS_S
        return bool(self._queue) and self._queue[0][0] + self._cfg.latency_s <= t + EPS_S

    def _resample(self, t: float, world) -> None:
        """The vehicle was moved (placed at the start): what was captured before the move gives no
        fix.  A "move" to the very pose of the newest capture (``liva-fsw sitl`` holds the vehicle at
        its start pose until the mission starts) is none: those frames stay good."""
        eta = np.asarray(world.plant.eta, float)
        with self._cv:
            last = self._last_capture_eta
            if last is not None and np.allclose(eta, last, rtol=0.0, atol=1e-9):
                return
            self._epoch += 1
            self._done.clear()

    def _true_pose(self, t: float) -> np.ndarray:
        t0, eta, eta_dot = self._pose_now
        return eta + eta_dot * (t - t0)

    # -- life cycle --------------------------------------------------------------------------------
    def _open(self) -> None:
        if self.use_render_process:
            try:
                self._renderer = RenderProcess(self.camera, self.pool_map, self._cfg).start()
            except Exception as exc:      # noqa: BLE001 - a camera that cannot start is a DriverError
                raise DriverError(f"camera-sim position: {exc}") from exc
        else:
            self.source.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="pose-mapper", daemon=True)
        self._thread.start()
        self.world.attach(self)

    def _close(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        else:
            self.source.close()

    def _render(self, t_cap: float, eta: np.ndarray, eta_dot: np.ndarray):
        if self._renderer is not None:
            frame = self._renderer.render(t_cap, eta, eta_dot, self._rendered)
            cpu, wall = frame.info["render_cpu_s"], frame.info["render_wall_s"]
        else:
            self._pose_now = (t_cap, eta, eta_dot)
            w0, c0 = time.perf_counter(), time.thread_time()
            frame = self.source.frame_at(t_cap, self._rendered)
            cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
        with self._stats_lock:
            self._rendered += 1
            self._render_cpu += cpu
            self._render_wall += wall
        return frame

    def _run(self) -> None:
        import cv2
        cv2.setNumThreads(1)
        while not self._stop.is_set():
            with self._cv:
                while not self._queue and not self._stop.is_set():
                    self._cv.wait(0.5)
                if self._stop.is_set():
                    return
                t_cap, eta, eta_dot, epoch = self._queue.popleft()
                self._busy += 1
                self._busy_deliver = t_cap + self._cfg.latency_s
                current = epoch == self._epoch
            try:
                # every frame the worker takes is rendered (in lockstep: every captured frame, so
                # the camera's noise stream stays the same whatever the timing); only those of the
                # current epoch are solved
                frame = self._render(t_cap, eta, eta_dot)
                if current:
                    if self._solved_epoch != epoch:
                        self.solver.reset_track()
                        self._solved_epoch = epoch
                    res = self.process(frame)
                    t_done = self.world.now()
                    with self._cv:
                        if epoch == self._epoch:
                            self._done.append((self._busy_deliver, res))
                    with self._stats_lock:
                        self._latency.append(max(self._busy_deliver, t_done) - t_cap)
                        self._t_first = t_cap if self._t_first is None else self._t_first
                        self._t_last = t_cap
            except Exception as exc:   # noqa: BLE001 - report, keep the worker alive
                self.error = exc
                self._reason = f"camera error: {exc}"
            finally:
                with self._cv:
                    self._busy -= 1
                    self._cv.notify_all()

    def process(self, frame):
        """Solve one frame; the result is published by ``latest()`` once its latency has passed."""
        c0 = time.thread_time()
        res = self.solver.solve(frame)
        with self._stats_lock:
            self._solve_cpu += time.thread_time() - c0
            self._frames += 1
            self._proc_sum += res.detail["processing_s"]
            self._proc_max = max(self._proc_max, res.detail["processing_s"])
            if res.fix is not None:
                self._fixes += 1
            else:
                self._reasons[res.reason.split(":")[0]] += 1
        return res

    # -- contract: never waits ---------------------------------------------------------------------
    def _publish(self, now: float) -> None:
        with self._cv:
            due = [d for d in self._done if d[0] <= now + EPS_S]
            self._done = [d for d in self._done if d[0] > now + EPS_S]
        for _, res in sorted(due, key=lambda d: d[0]):
            if res.fix is not None:
                self._fix = res.fix
            self._reason = res.reason

    def latest(self) -> PositionFix | None:
        self._publish(self.world.now())
        return self._fix

    def no_fix_reason(self) -> str | None:
        self._publish(self.world.now())
        return self._reason

    def stats(self) -> dict:
        """The mapper's figures plus what the camera achieved: captures, frames dropped by a busy
        worker, fix rate over the captured span, capture -> fix latency (median, p99, max), render
        and solve cost per frame (CPU, and wall for the render)."""
        out = super().stats()
        with self._stats_lock:
            lat = np.asarray(self._latency, float)
            n_r = max(self._rendered, 1)
            span = (self._t_last - self._t_first) if self._t_first is not None else 0.0
            out.update({
                "resolution_px": [int(self.camera.width), int(self.camera.height)],
                "fps": self._cfg.fps, "latency_floor_s": self._cfg.latency_s,
                "render_process": self._renderer is not None or self.use_render_process,
                "lockstep": self.lockstep,
                "captures": self._captures, "rendered": self._rendered, "dropped": self._dropped,
                "fix_rate_hz": (self._fixes - 1) / span if span > 0 and self._fixes > 1 else None,
                "render_cpu_mean_s": self._render_cpu / n_r, "render_wall_mean_s": self._render_wall / n_r,
                "solve_cpu_mean_s": self._solve_cpu / max(self._frames, 1),
                "latency_s": None if lat.size == 0 else {
                    "median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                    "max": float(lat.max()), "n": int(lat.size)},
            })
        return out
