"""The real-time camera SITL (issue 10 item 2): rendered pool-camera frames through the REAL pose
mapper as the position source of ``liva-fsw sitl --camera``.

* the render process (sim/pool_camera.py ``RenderProcess``) renders exactly what the in-process
  camera renders, says a bad frame and lives on, and leaves neither a process nor a shared-memory
  segment behind;
* in real time a capture that finds the mapper busy replaces the waiting one (the camera's latest
  frame mode): the old twin rendered every capture, so a slow machine built an ever older
  backlog and the stale-position failsafe held the vehicle before the mission started;
* a flight whose mission never starts ends with one line saying which check held it and why, and
  exit code 4 (the old code sat in idle for ever, then died with a "no mission metrics"
  traceback);
* a short real-time flight: fixes from the mapper at the configured camera rate, mission metrics,
  finite PWM inside the limits.
No wall-clock threshold is asserted: rates are counted on the world's clock, against the
configured frame rate.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from liva_fsw.core import registry
from liva_fsw.sim.pool_camera import RenderError, RenderProcess, SimCamera, SimCameraConfig
from polling import wait_until
from test_camera_common import camera, small_map

ETA = np.array([0.3, -0.2, -0.3, 0.02, -0.03, 0.4])
ETA_DOT = np.array([0.2, 0.1, 0.0, 0.0, 0.0, 0.05])


@pytest.mark.subprocess
def test_render_process_renders_what_the_in_process_camera_renders():
    cam, pm = camera().scaled(320, 240), small_map()
    cfg = SimCameraConfig(seed=7, blackout_prob=0.0, realtime=False)
    local = SimCamera(cam, pm, lambda t: ETA + ETA_DOT * (t - 0.5), cfg, t0=0.0)
    local.open()
    rp = RenderProcess(cam, pm, cfg).start()
    try:
        assert rp.alive and rp.build_s is not None
        for k, t in enumerate((0.5, 0.6, 0.7)):
            f = rp.render(t, ETA + ETA_DOT * (t - 0.5), ETA_DOT, k)
            ref = local.frame_at(t, k)
            assert f.t == t and f.index == k and f.image.shape == (240, 320)
            assert np.array_equal(f.image, ref.image)           # same pixels, same noise stream
            assert f.info["render_cpu_s"] > 0 and f.info["blackout"] is False
        # a bad pose is said, and the process renders the next frame
        with pytest.raises(RenderError, match="6 finite numbers"):
            rp.render(0.8, np.full(6, np.nan), ETA_DOT, 3)
        assert rp.render(0.9, ETA, ETA_DOT, 4).image.shape == (240, 320)
        shm_name = rp._shm.name
        proc = rp._proc
    finally:
        rp.close()
    assert not proc.is_alive() and not rp.alive
    assert not Path("/dev/shm", shm_name.lstrip("/")).exists()
    with pytest.raises(RenderError, match="not running"):
        rp.render(1.0, ETA, ETA_DOT, 5)


@pytest.mark.realtime
def test_realtime_twin_replaces_a_waiting_capture_instead_of_a_backlog(monkeypatch):
    """Real time, the mapper stuck on one frame while the world runs 1 s (10 captures at 10 fps):
    at most one capture waits; when the mapper is free it solves the NEWEST capture, so the
    published fix is at most a frame old instead of a second."""
    from liva_fsw.core.vehicle import load_vehicle
    from liva_fsw.sim.twins import SimWorld
    world = SimWorld(load_vehicle(), clock="realtime")
    world.plant.eta = np.array([0.3, -0.2, -0.3, 0.0, 0.0, 0.4])
    drv = registry.load("position", "camera-sim")(
        {"fps": 10.0, "latency_s": 0.0, "render_process": False, "camera": {"blackout_prob": 0.0}}, world=world)
    assert not drv.lockstep and not drv.use_render_process
    gate, entered = threading.Event(), threading.Event()
    solve = drv.solver.solve
    seen = []

    def stuck_once(frame):
        seen.append(frame.t)
        if len(seen) == 1:
            entered.set()
            gate.wait(60.0)
        return solve(frame)

    monkeypatch.setattr(drv.solver, "solve", stuck_once)
    world.plant.nu = np.zeros(6)
    with drv:
        t0 = world.t
        world.advance_to(t0 + 0.002)                     # the first capture
        assert entered.wait(30.0)
        for k in range(1, 11):                            # 1 s of world time, by hand
            world.advance_to(t0 + 0.002 + 0.1 * k)
        with drv._cv:
            assert len(drv._queue) == 1                   # one waiting capture, not ten
        st = drv.stats()
        assert st["captures"] == 11 and st["dropped"] == 9
        newest = drv._queue[0][0]
        gate.set()
        assert wait_until(lambda: drv.stats()["frames"] >= 2, 30.0)
        assert seen[1] == newest                          # the newest capture was solved next
        assert wait_until(lambda: drv.latest() is not None and drv.latest().t == newest, 30.0)
        st = drv.stats()
        assert st["fixes"] == 2 and st["latency_s"]["n"] == 2 and st["latency_s"]["max"] >= 0.0


def _sitl(args, tmp_path, timeout=300):
    env = dict(os.environ, MAVLINK20="1")
    return subprocess.run([sys.executable, "-m", "liva_fsw", "sitl", "--no-live", *args],
                          capture_output=True, text=True, timeout=timeout, env=env, cwd=str(tmp_path))


@pytest.mark.e2e
@pytest.mark.subprocess
@pytest.mark.realtime
def test_sitl_whose_mission_never_starts_says_which_check_held_it(tmp_path):
    """A camera that never sees a marker (every frame a blackout): the auto arm waits for a fresh
    position for ever.  SITL stops after --start-timeout and says in one line what held it."""
    from liva_fsw.core.config import data_path
    src = data_path("daemon_sitl_camera.toml").read_text()
    old = 'options = { fps = 15.0, latency_s = 0.0, render_process = true, resolution_px = [320, 240] }'
    assert old in src
    cfg = tmp_path / "blind.toml"
    cfg.write_text(src.replace(old, old[:-2] + ", camera = { blackout_prob = 1.0 } }"))
    p = _sitl(["--config", str(cfg), "--duration", "5", "--start-timeout", "3", "--quiet",
               "--log", str(tmp_path / "blind.mcap")], tmp_path)
    assert p.returncode == 4, p.stdout[-2000:] + p.stderr[-4000:]
    assert "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("liva-fsw sitl:")]
    assert len(lines) == 1, p.stderr[-3000:]
    line = lines[0]
    assert "no mission metrics" in line and "mission not started 3 s after the daemon was ready" in line
    assert "position none" in line and "stale_position failsafe" in line
    assert "no markers detected" in line            # the mapper's own reason


@pytest.mark.e2e
@pytest.mark.subprocess
@pytest.mark.realtime
def test_short_realtime_camera_sitl_flies_on_the_mappers_fixes(tmp_path):
    duration = 12.0
    log = tmp_path / "cam.mcap"
    p = _sitl(["--camera", "--scenario", "vehicle-tracking", "--trajectory", "r1-pool",
               "--duration", str(duration), "--json", "--quiet", "--log", str(log)], tmp_path)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-4000:]
    m = json.loads(p.stdout)["sitl"]
    pos = m["drivers"]["position"]
    # the position source was the camera through the mapper, rendered in its own process
    assert pos["render_process"] is True and pos["resolution_px"] == [320, 240] and pos["fps"] == 15.0
    # captures follow the configured rate on the world's clock (boot + arm + mission >= duration)
    assert pos["captures"] >= 0.9 * pos["fps"] * duration
    # fixes came from the mapper at that rate: most captures solved (some may be replaced by a
    # newer one on a busy machine, a few see too few markers)
    assert pos["fixes"] >= 0.5 * pos["captures"], pos
    assert pos["fix_rate_hz"] is not None and pos["fix_rate_hz"] >= 0.5 * pos["fps"], pos
    assert pos["latency_s"]["n"] == pos["frames"] and pos["latency_s"]["median"] > 0.0   # causality
    # the mission produced metrics, effort included, with finite PWM inside the limits
    assert m["missions"] >= 1 and m["mission_s"] > 1.0
    assert all(np.isfinite(v) for v in m["iae"].values()) and np.isfinite(m["isci"])
    assert m["chatter"] is not None and np.isfinite(m["chatter"]["tv_us_per_s_mean"])
    from liva_fsw.core.vehicle import load_vehicle
    tm = load_vehicle().thrusters
    pw = m["mission_pwm_us"]
    assert pw["finite"] and pw["ticks"] > 100
    assert tm.pwm_min_us <= pw["min"] <= pw["max"] <= tm.pwm_max_us
    assert m["neutral_confirmed"] is True


def test_no_mission_reason_names_the_failsafe_that_held_an_armed_vehicle():
    """The one line when the daemon armed but a failsafe held it before the start (a flight log
    with no mission): the first failsafe that triggered, with its own reason; else the health
    checks that kept the auto arm back, with the failsafe whose limit each uses."""
    from types import SimpleNamespace
    from liva_fsw.app.daemon.state import Mode
    from liva_fsw.app.sitl import Sitl

    class Pos:
        def latest(self):
            return None

        def no_fix_reason(self):
            return "no markers detected"

        def stats(self):
            return {"fixes": 0, "captures": 40, "fix_rate_hz": None}

    events = [{"kind": "transition", "message": "idle -> armed"},
              {"kind": "failsafe", "event": "triggered", "name": "thruster_link",
               "message": "failsafe thruster_link triggered: thruster output link lost -> neutral"}]
    d = SimpleNamespace(events=events, sm=SimpleNamespace(mode=Mode.ABORT), clock=SimpleNamespace(now=lambda: 12.0),
                        health=lambda now: (False, "position none; thruster link: down"), position=Pos(),
                        cfg=SimpleNamespace(failsafes={"stale_position": SimpleNamespace(threshold=0.5)}))
    s = Sitl.__new__(Sitl)
    s.daemon = d
    why = s._held_reason()
    assert why.startswith("held by failsafe thruster_link (failsafe thruster_link triggered: thruster output link lost")
    assert "position source: no markers detected" in why and "0 fixes of 40 captures" in why
    assert "\n" not in why
    events.pop()                                     # no failsafe: the checks that keep the arm back
    why = s._held_reason()
    assert why.startswith("auto arm refused: position none (the stale_position failsafe's limit); "
                          "thruster link: down (the thruster_link failsafe's limit)")
    d.health = lambda now: (_ for _ in ()).throw(RuntimeError("closed"))
    assert "health unknown (RuntimeError: closed)" in s._held_reason()   # never raises
