"""Stalls and in-range but hostile input (issue 11), on the in-process daemon with the simulated
backend and a fast clock (deterministic: a stall is simulated time jumping ahead of the loop).

* twenty 1 s stalls a few ticks apart while armed, then ``disarm`` and ``arm``: the stall is a
  fault (failsafe, noted), the estimator and the observer start afresh from the newest samples,
  the observer stays finite, and arming succeeds.  On the old code the observer integrated dt =
  1 s with no cap, reached 5e252, the ticks failed from then on, and ``arm`` was refused forever
  ("sensors not healthy (estimator not ready)").
* a stall while armed triggers the ``loop_stall`` failsafe (its action: warn by default, here hold).
* a hold that fails (the vehicle far from the held point for the window) escalates to surface.
* ``set_gains``: ``a = 1e-3`` (in range, 1600x below the flying value) is refused; gains are
  refused mid-mission unless ``daemon.gains_in_mission``; within the factor they pass.
* a waypoint 999 m deep, beyond the depth limit, or outside the pool box is refused, at start and
  in the config file.
"""
from __future__ import annotations

import asyncio
import dataclasses
import math

import numpy as np
import pytest

from liva_fsw.app.daemon import Daemon, new_event_loop
from liva_fsw.app.daemon.commands import CommandError
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.app.daemon.state import Mode, TransitionError
from liva_fsw.core.config import ConfigError, data_path
from liva_fsw.sim.backend import SimBackend


def sim_config(tmp_path, **kw):
    cfg = load_daemon_config(None)
    return cfg.with_(telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                     sim=dataclasses.replace(cfg.sim, auto_arm=False, exit_when_done=False),
                     log=dataclasses.replace(cfg.log, enabled=False), **kw)


async def until(d: Daemon, pred, sim_s: float, what: str):
    t_end = d.clock.now() + sim_s
    while not pred():
        if d.clock.now() > t_end:
            raise AssertionError(f"not within {sim_s} s of simulated time: {what}")
        await asyncio.sleep(0)


def fly(cfg, script):
    d = Daemon(cfg, backend=SimBackend(cfg), quiet=True)
    result = {}

    async def main():
        task = asyncio.create_task(d.run())
        try:
            while not d.ready:
                await asyncio.sleep(0.001)
            result["value"] = await script(d)
        finally:
            d.request_stop("test done")
        return await task

    loop = new_event_loop()
    try:
        code = loop.run_until_complete(main())
    finally:
        loop.close()
    return d, code, result.get("value")


async def stall(d: Daemon, seconds: float) -> None:
    """The loop does not run for ``seconds`` while the world goes on (simulated time jumps)."""
    ticks = d.stats.ticks
    d.backend.advance_to(d.clock.now() + seconds)
    await until(d, lambda: d.stats.ticks > ticks + 2, 1.0, "ticks after the stall")


def healthy(d):
    return d.health(d.clock.now())[0]


@pytest.mark.slow
def test_stalls_then_arm(tmp_path):
    cfg = sim_config(tmp_path)

    async def script(d):
        await until(d, lambda: healthy(d), 2.0, "healthy sensors")
        await d.command("arm", {})
        for _ in range(20):                    # 1 s stalls, a few ticks apart
            await stall(d, 1.0)
            assert np.all(np.isfinite(d.pipe.obs)) and np.abs(d.pipe.obs).max() < 1e3
        await d.command("disarm", {})
        await until(d, lambda: healthy(d), 2.0, "healthy sensors after the stalls")
        reply = await d.command("arm", {})
        assert reply["mode"] == "armed"
        await until(d, lambda: d.clock.now() > d.sm.since + 1.0, 3.0, "1 s armed")
        return d.sm.mode, np.abs(d.pipe.obs).max()

    d, code, (mode, obs_max) = fly(cfg, script)
    assert code == 0
    assert mode == Mode.ARMED and math.isfinite(obs_max)
    assert d.stalls >= 20 and d.reinits >= 20
    assert any("stalled" in e["message"] and "re-initialised" in e["message"] for e in d.events)


@pytest.mark.slow
def test_stall_when_armed_is_a_failsafe(tmp_path):
    # default action "warn" (noted, and the estimator starts afresh); "hold" aborts
    cfg = load_daemon_config(None)
    fs = dict(cfg.failsafes)
    fs["loop_stall"] = dataclasses.replace(fs["loop_stall"], action="hold")
    cfg = sim_config(tmp_path, failsafes=fs)

    async def script(d):
        await until(d, lambda: healthy(d), 2.0, "healthy sensors")
        await d.command("arm", {})
        await stall(d, 0.8)
        return d.sm.mode, d.action

    d, code, (mode, action) = fly(cfg, script)
    assert (mode, action) == (Mode.ABORT, "hold")
    assert any(e.get("name") == "loop_stall" and e.get("event") == "triggered" for e in d.events)


@pytest.mark.slow
def test_failing_hold_escalates_to_surface(tmp_path):
    cfg = load_daemon_config(None)
    fs = dict(cfg.failsafes)
    fs["hold_error"] = dataclasses.replace(fs["hold_error"], threshold=1.0, window_s=1.0)
    cfg = sim_config(tmp_path, failsafes=fs)

    async def script(d):
        await until(d, lambda: healthy(d), 2.0, "healthy sensors")
        await d.command("arm", {})
        far = d.hold_ref.copy()
        far[0, 0] += 4.0                       # a hold the vehicle cannot keep (4 m away)
        d.hold_ref = far
        await until(d, lambda: d.sm.mode == Mode.ABORT, 10.0, "the hold escalates")
        return d.action

    d, code, action = fly(cfg, script)
    assert action == "surface"
    assert any(e.get("name") == "hold_error" and e.get("event") == "triggered" for e in d.events)


@pytest.mark.slow
def test_gain_changes_bounded_and_not_mid_mission(tmp_path):
    cfg = sim_config(tmp_path, mission=dataclasses.replace(load_daemon_config(None).mission, trajectory="hold",
                                                           duration_s=30.0))

    async def script(d):
        await until(d, lambda: healthy(d), 2.0, "healthy sensors")
        a_x = d.gains.get("x", "a")
        with pytest.raises(CommandError, match="too far from the flying"):
            await d.command("set_gains", {"gains": {ax: {"a": 1e-3} for ax in ("x", "y", "z", "phi", "theta", "psi")}})
        assert d.gains.get("x", "a") == a_x
        await d.command("set_gains", {"axis": "x", "gains": {"a": a_x * 1.5, "K_I": 0.1}})
        assert d.gains.get("x", "a") == a_x * 1.5
        await d.command("arm", {})
        await d.command("start", {})
        with pytest.raises(TransitionError, match="mission"):
            await d.command("set_gains", {"axis": "x", "gains": {"a": a_x}})
        return a_x

    d, code, a_x = fly(cfg, script)
    assert d.gains.get("x", "a") == a_x * 1.5


@pytest.mark.slow
def test_gains_in_mission_when_allowed(tmp_path):
    cfg = sim_config(tmp_path, gains_in_mission=True)

    async def script(d):
        await until(d, lambda: healthy(d), 2.0, "healthy sensors")
        await d.command("arm", {})
        await d.command("start", {"trajectory": "hold", "duration_s": 20.0})
        kp = d.gains.get("z", "K_P")
        await d.command("set_gains", {"axis": "z", "gains": {"K_P": kp * 1.2}})
        with pytest.raises(CommandError, match="factor 2"):
            await d.command("set_gains", {"axis": "z", "gains": {"K_P": kp * 5}})
        return kp

    d, code, kp = fly(cfg, script)
    assert abs(d.gains.get("z", "K_P") - kp * 1.2) < 1e-12


@pytest.mark.slow
def test_waypoints_checked_against_depth_limit_and_pool(tmp_path):
    cfg = sim_config(tmp_path)

    async def script(d):
        await until(d, lambda: healthy(d), 2.0, "healthy sensors")
        await d.command("arm", {})
        errors = []
        for wp in ([0.0, 0.0, 999.0, 0.0], [0.0, 0.0, 0.95, 0.0], [7.0, 0.0, 0.2, 0.0], [0.0, -4.9, 0.2, 0.0],
                   [0.0, 0.0, -2.8, 0.0]):
            with pytest.raises(CommandError) as ei:
                await d.command("start", {"trajectory": "waypoints", "waypoints": [wp]})
            errors.append(str(ei.value))
        assert d.sm.mode == Mode.ARMED
        await d.command("start", {"trajectory": "waypoints", "waypoints": [[0.5, 0.5, 0.5, 0.0]]})
        return errors

    d, code, errors = fly(cfg, script)
    assert "waypoints[0][2] = 999.0" in errors[0] and "depth limit" in errors[0]
    assert "floor" in errors[1] and "[-2.6, 0.8] m" in errors[1]
    assert "waypoints[0][0] = 7.0" in errors[2] and "walls" in errors[2]
    assert "waypoints[0][1]" in errors[3]
    assert "surface" in errors[4]


def test_waypoints_in_config_checked(tmp_path):
    text = data_path("daemon_sim.toml").read_text()
    bad = text.replace("waypoints = [[1.0, 0.0, 0.5, 0.0],", "waypoints = [[1.0, 0.0, 999.0, 0.0],")
    assert bad != text
    (tmp_path / "d.toml").write_text(bad)
    with pytest.raises(ConfigError, match=r"mission\.waypoints\[0\]\[2\] = 999\.0: a depth within the depth limit \(20 m"):
        load_daemon_config(tmp_path / "d.toml")
    deep = text.replace("threshold_m = 20.0 ", "threshold_m = 0.3 ")
    assert deep != text
    (tmp_path / "e.toml").write_text(deep)
    with pytest.raises(ConfigError, match=r"waypoints\[0\]\[2\] = 0\.5: a depth within the depth limit \(0\.3 m"):
        load_daemon_config(tmp_path / "e.toml")


def test_pipeline_observer_finite_through_stalls():
    """The dt cap at the pipeline (any user, not only the daemon): 20 one-second gaps a few ticks
    apart.  Without it the observer reached 5e183 and every tick after failed."""
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.core.pipeline import ControlPipeline
    from liva_fsw.core.vehicle import load_vehicle
    p = ControlPipeline(load_vehicle(), load_gains("hybrid"), "hybrid", 1e-3)
    ref = np.zeros((3, 6))
    ref[0, 2] = 0.5
    t = 0.0
    for k in range(600):
        t += 1e-3 + (1.0 if k % 3 == 2 and k < 60 else 0.0)
        p.push_eta(t, 0.01 * np.sin(t) * np.ones(6))
        out = p.tick(t, ref)
    assert out.ok and np.all(np.isfinite(p.obs)) and np.abs(p.obs[:2]).max() < 10.0
