"""The PoseMapper PositionSource end to end: simulated camera in real time (worker thread,
latest() only reads), image-folder and video replay with a corrupt file, config errors."""
from __future__ import annotations

import math
import threading
import time

import cv2
import numpy as np
import pytest

from liva_fsw.core.config import ConfigError
from liva_fsw.core import registry
from liva_fsw.core.ports import PositionSource
from liva_fsw.drivers.frames import ImageFolderSource, VideoFileSource, open_source
from liva_fsw.drivers.pose_mapper import PoseMapper
from liva_fsw.sim.pool_camera import SimCamera, SimCameraConfig
from test_camera_common import camera, render_eta, small_map


def slow_circle(t: float) -> np.ndarray:
    """A slow circle 1.5 m above the small map's floor."""
    return np.array([0.4 * math.cos(0.3 * t), 0.4 * math.sin(0.3 * t), -0.5, 0.0, 0.0, 0.1 * t])


def wait_for(pred, timeout_s: float = 20.0):
    """Poll until pred() is true (a time-out, not a speed threshold: the test fails only if the
    worker never delivers)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_registered_as_the_camera_position_driver():
    cls = registry.load("position", "camera")
    assert cls is PoseMapper and issubclass(cls, PositionSource)


@pytest.mark.realtime
def test_end_to_end_on_the_simulated_camera():
    cfg = {"source": {"kind": "sim", "fps": 20.0, "latency_s": 0.05, "blackout_prob": 0.0}}
    drv = PoseMapper(cfg, true_pose=slow_circle, camera=camera(), pool_map=small_map())
    assert drv.latest() is None and drv.no_fix_reason() == "no frame yet"
    with drv:
        assert drv.is_open
        assert wait_for(lambda: drv.stats()["fixes"] >= 5), (drv.no_fix_reason(), drv.stats())
        fix = drv.latest()
        now = time.monotonic()
        # stamped with the capture time: at least the latency old, never in the future
        assert fix.t <= now - 0.05 + 1e-6
        err = np.linalg.norm(fix.xyz - slow_circle(fix.t)[:3])
        assert err < 0.02, err
        assert drv.no_fix_reason() is None or isinstance(drv.no_fix_reason(), str)
        st = drv.stats()
        assert st["frames"] >= st["fixes"] >= 5 and st["processing_mean_s"] > 0
        # fixes come from the worker thread; latest() is a plain read from this one
        assert any(t.name == "pose-mapper" for t in threading.enumerate())
    assert not drv.is_open
    drv.close()                                       # idempotent
    assert not any(t.name == "pose-mapper" for t in threading.enumerate())


def test_sim_camera_paces_frames_with_latency():
    class FakeClock:
        def __init__(self):
            self.t = 100.0

        def __call__(self):
            return self.t

        def sleep(self, dt):
            self.t += dt

    clk = FakeClock()
    cam = SimCamera(camera(), small_map(), slow_circle,
                    SimCameraConfig(fps=10.0, latency_s=0.08, blackout_prob=0.0), clock=clk, sleep=clk.sleep)
    cam.open()
    f0 = cam.read(1.0)
    assert f0.t == pytest.approx(100.0) and clk.t == pytest.approx(100.08)
    f1 = cam.read(1.0)
    assert f1.t == pytest.approx(100.1) and clk.t == pytest.approx(100.18)
    clk.t += 0.55                                     # the reader stalls: overdue frames are dropped
    f2 = cam.read(1.0)
    assert f2.t == pytest.approx(100.6) and cam.skipped == 4      # frames 2..5
    assert np.allclose(f2.truth, slow_circle(f2.t))
    cam.close()


def test_image_folder_replay_with_a_corrupt_file(tmp_path):
    etas = [slow_circle(0.2 * k) for k in range(6)]
    rows = ["file,t_s"]
    for k, eta in enumerate(etas):
        name = f"f{k:03d}.png"
        cv2.imwrite(str(tmp_path / name), render_eta(eta, seed=k).image)
        rows.append(f"{name},{0.2 * k}")
    (tmp_path / "f003.png").write_bytes(b"\x89PNG not really")       # corrupt on disk
    (tmp_path / "timestamps.csv").write_text("\n".join(rows) + "\n")
    fixes, reasons = [], []
    drv = PoseMapper({"source": {"kind": "folder", "path": str(tmp_path), "realtime": False}},
                     camera=camera(), pool_map=small_map())
    orig = drv.process

    def spy(frame):
        r = orig(frame)
        (fixes if r.fix is not None else reasons).append((frame.t, r.fix, r.reason))
        return r

    drv.process = spy
    t_open = time.monotonic()
    with drv:
        assert wait_for(lambda: drv.no_fix_reason() == "end of recording")
    assert len(fixes) == 5 and len(reasons) == 1
    assert reasons[0][2].startswith("corrupt frame")
    for t, fix, _ in fixes:
        k = round((t - t_open) / 0.2)                               # capture times from timestamps.csv
        assert np.linalg.norm(fix.xyz - etas[k][:3]) < 0.02


def test_video_file_replay(tmp_path):
    path = tmp_path / "dive.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480), isColor=True)
    assert vw.isOpened()
    etas = [slow_circle(0.1 * k) for k in range(5)]
    for k, eta in enumerate(etas):
        vw.write(cv2.cvtColor(render_eta(eta, seed=k).image, cv2.COLOR_GRAY2BGR))
    vw.release()
    src = VideoFileSource(path, clock=lambda: 50.0)
    src.open()
    from liva_fsw.drivers.pose_solver import MarkerPoseSolver
    s = MarkerPoseSolver(camera(), small_map())
    n = 0
    while (f := src.read()) is not None:
        assert f.t == pytest.approx(50.0 + 0.1 * n, abs=1e-6)
        r = s.solve(f)
        assert r.fix is not None, r.reason
        assert np.linalg.norm(r.fix.xyz - etas[n][:3]) < 0.03       # JPEG-compressed frames
        n += 1
    assert n == 5 and src.finished
    src.close()


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"source.kind = 'webcam': one of v4l2, gstreamer, video, folder, sim"):
        open_source({"kind": "webcam"})
    with pytest.raises(ConfigError, match=r"source.devise = '/dev/video2': not an option of a 'v4l2' source"):
        open_source({"kind": "v4l2", "devise": "/dev/video2"})
    with pytest.raises(ConfigError, match=r"'sim' needs a true_pose"):
        PoseMapper({"source": {"kind": "sim"}}, camera=camera(), pool_map=small_map())
    with pytest.raises(ConfigError, match=r"source.fps = 0"):
        PoseMapper({"source": {"kind": "sim", "fps": 0}}, true_pose=slow_circle, camera=camera(), pool_map=small_map())
    with pytest.raises(ConfigError, match=r"drivers.position.options.min_marker = 2: an unknown key \(did you mean 'min_markers'\?\)"):
        PoseMapper({"min_marker": 2}, true_pose=slow_circle, camera=camera(), pool_map=small_map())
    with pytest.raises(ConfigError, match=r"drivers.position.options.min_markers = 0"):
        PoseMapper({"min_markers": 0, "source": {"kind": "sim"}}, true_pose=slow_circle,
                   camera=camera(), pool_map=small_map())


def test_missing_device_or_folder_is_a_driver_error(tmp_path):
    from liva_fsw.core.ports import DriverError
    drv = PoseMapper({"source": {"kind": "folder", "path": str(tmp_path / "nope")}}, camera=camera(), pool_map=small_map())
    with pytest.raises(DriverError, match="does not exist"):
        drv.open()
    assert not drv.is_open
    with pytest.raises(DriverError, match="no images"):
        ImageFolderSource(tmp_path).open()


@pytest.mark.slow
def test_camera_sim_driver_on_the_simulated_world():
    """The daemon's simulated backend with x, y, z from the mapper: frames rendered from the
    SimWorld's true pose, fixes stamped with the capture time, visible after the latency."""
    from liva_fsw.sim.twins import SimWorld
    from liva_fsw.core.vehicle import load_vehicle
    world = SimWorld(load_vehicle(), clock="fast")
    world.plant.eta = np.array([0.3, -0.2, -0.3, 0.0, 0.0, 0.4])
    cls = registry.load("position", "camera-sim")
    drv = cls({"world": world, "fps": 10.0, "latency_s": 0.05, "camera": {"blackout_prob": 0.0}})
    assert drv.lockstep
    truth = {}
    with drv:
        seen = []
        for k in range(1, 801):                      # 0.8 s of simulated time in 1 ms steps
            world.advance_to(k * 1e-3)
            truth[round(world.t, 6)] = world.plant.eta.copy()
            if k % 10 == 0:
                fix = drv.latest()
                if fix is not None and (not seen or fix.t != seen[-1].t):
                    assert world.now() >= fix.t + 0.05 - 1e-9          # not before its latency
                    seen.append(fix)
        assert len(seen) >= 6, (drv.no_fix_reason(), drv.stats())
        for fix in seen:
            eta = truth[round(fix.t, 6)]
            assert np.linalg.norm(fix.xyz - eta[:3]) < 0.02
        # capture times are 0.1 s apart (10 fps)
        assert np.allclose(np.diff([f.t for f in seen]), 0.1, atol=1.5e-3)
    with pytest.raises(Exception, match="needs options\\['world'\\]"):
        cls({})


@pytest.mark.slow
def test_camera_sim_latest_never_waits_and_time_waits_for_due_frames(monkeypatch):
    """On the fast clock a fix is visible at its delivery instant (capture + latency) because the
    world's step to that instant waits for the worker; ``latest()`` itself never waits."""
    from liva_fsw.sim import camera_twin
    from liva_fsw.sim.twins import SimWorld
    from liva_fsw.core.vehicle import load_vehicle
    monkeypatch.setattr(camera_twin, "WORKER_WAIT_S", math.inf)      # no escape hatch: a wait is a wait
    world = SimWorld(load_vehicle(), clock="fast")
    world.plant.eta = np.array([0.3, -0.2, -0.3, 0.0, 0.0, 0.4])
    drv = registry.load("position", "camera-sim")({"fps": 10.0, "latency_s": 0.05, "camera": {"blackout_prob": 0.0}},
                                                  world=world)
    assert drv.needs_world and drv.lockstep
    gate, entered = threading.Event(), threading.Event()
    solve = drv.solver.solve

    def stuck_solve(frame):
        entered.set()
        gate.wait()
        return solve(frame)

    monkeypatch.setattr(drv.solver, "solve", stuck_solve)
    with drv:
        world.advance_to(0.001)                         # the first capture, at t = 1 ms
        assert entered.wait(30.0)
        stepper = threading.Thread(target=world.advance_to, args=(0.051,))
        stepper.start()
        assert wait_for(lambda: world.t >= 0.051 - 1e-9)
        assert stepper.is_alive()                       # held at the delivery instant by the stuck worker
        reader = threading.Thread(target=lambda: (drv.latest(), drv.no_fix_reason()))
        reader.start()
        reader.join(30.0)
        assert not reader.is_alive()                    # latest() answered while the worker is stuck
        assert drv.latest() is None
        gate.set()
        stepper.join(30.0)
        assert not stepper.is_alive()
        fix = drv.latest()                              # visible at exactly capture + latency
        assert fix is not None and fix.t == pytest.approx(0.001) and world.now() == pytest.approx(0.051)
