"""One test per failsafe, each triggered on the simulated backend (in-process daemon, fast clock).

Every test flies the real Daemon (real drivers from the registry, real pipeline, real MCAP log)
and injects the hazard through the simulated drivers' failure modes or the config's thresholds,
then checks the state machine, the action taken, the PWM that reached the simulated board, and
that the log records the event.
"""
from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from liva_fsw.app.daemon import EXIT_NOT_NEUTRAL, EXIT_OK, Daemon, new_event_loop
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.app.daemon.failsafe import FailsafeConfig
from liva_fsw.app.flightlog import read_log
from liva_fsw.app.daemon.state import Mode
from liva_fsw.sim.backend import SimBackend


def sim_config(tmp_path, *, duration=30.0, failsafe: dict | None = None, mission: dict | None = None,
               attitude: dict | None = None, position: dict | None = None):
    cfg = load_daemon_config(None)
    fs = dict(cfg.failsafes)
    for name, kw in (failsafe or {}).items():
        fs[name] = dataclasses.replace(fs[name], **kw)
    m = dataclasses.replace(cfg.mission, duration_s=duration, **(mission or {}))
    att = cfg.attitude
    if attitude:
        att = dataclasses.replace(att, options={**att.options, **attitude})
    pos = cfg.position
    if position:
        pos = dataclasses.replace(pos, options={**pos.options, **position})
    return cfg.with_(failsafes=fs, mission=m, attitude=att, position=pos,
                     telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                     sim=dataclasses.replace(cfg.sim, auto_arm=False, exit_when_done=False),
                     log=dataclasses.replace(cfg.log, dir=str(tmp_path), fsync=False))


async def until(d: Daemon, pred, sim_s: float, what: str):
    t_end = d.clock.now() + sim_s
    while not pred():
        if d.clock.now() > t_end:
            raise AssertionError(f"not within {sim_s} s of simulated time: {what}")
        await asyncio.sleep(0)


def fly(cfg, script, tmp_path, **kw):
    """Run the daemon with a script coroutine beside it; returns (daemon, exit code, script result)."""
    d = Daemon(cfg, backend=SimBackend(cfg), log_path=tmp_path / "flight.mcap", quiet=True, **kw)
    result = {}

    async def main():
        task = asyncio.create_task(d.run())
        try:
            await until_ready(d)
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


async def until_ready(d: Daemon):
    while not d.ready:
        await asyncio.sleep(0.001)


async def arm_and_start(d: Daemon, **start):
    await until(d, lambda: d.health(d.clock.now())[0], 2.0, "healthy sensors")
    await d.command("arm", {})
    await d.command("start", start)
    assert d.sm.mode == Mode.MISSION


def fired(d: Daemon, name: str) -> list[dict]:
    return [e for e in d.events if e.get("kind") == "failsafe" and e.get("name") == name
            and e.get("event") == "triggered"]


def board_output(d: Daemon) -> np.ndarray:
    out = d.thrusters.output()
    assert out is not None
    return np.asarray(out)


def log_events(tmp_path) -> list[str]:
    return [e["message"] for e in read_log(tmp_path / "flight.mcap").events]


def test_stale_imu_surfaces_then_neutral_without_imu(tmp_path):
    cfg = sim_config(tmp_path)

    async def script(d):
        await arm_and_start(d)
        await until(d, lambda: d.clock.now() - d.t_mission0 > 1.0, 5, "1 s of mission")
        t_fail = d.clock.now()
        d.attitude.fail("silence")
        await until(d, lambda: fired(d, "stale_imu"), 2.0, "stale_imu failsafe")
        t_fired = fired(d, "stale_imu")[0]["t"]
        await until(d, lambda: d.clock.now() > t_fired + 0.1, 1.0, "after the failsafe")
        return t_fail, t_fired

    d, code, (t_fail, t_fired) = fly(cfg, script, tmp_path)
    assert code == EXIT_OK
    thr = cfg.failsafes["stale_imu"].threshold
    assert thr <= t_fired - t_fail <= thr + 0.01          # fired once the sample was thr old
    assert d.sm.mode == Mode.ABORT and d.action == "surface"
    # surface needs the IMU: with it gone the vehicle is left to its buoyancy, thrust neutral
    assert np.allclose(d.last_pwm, d.neutral)
    assert np.allclose(board_output(d), d.neutral)
    assert any("stale_imu triggered" in m for m in log_events(tmp_path))


@pytest.mark.slow
def test_stale_position_holds_attitude_with_imu(tmp_path):
    cfg = sim_config(tmp_path)

    async def script(d):
        await arm_and_start(d)
        await until(d, lambda: d.clock.now() - d.t_mission0 > 1.0, 5, "1 s of mission")
        d.position.fail("silence")
        await until(d, lambda: fired(d, "stale_position"), 2.0, "stale_position failsafe")
        t = d.clock.now()
        await until(d, lambda: d.clock.now() > t + 2.0, 3.0, "2 s of hold")
        return None

    d, code, _ = fly(cfg, script, tmp_path)
    assert code == EXIT_OK
    assert d.sm.mode == Mode.ABORT and d.action == "hold"
    # attitude still controlled with the IMU: thrust is live (not neutral) and bounded
    assert not np.allclose(d.last_pwm, d.neutral)
    assert np.all(np.isfinite(d.last_pwm))
    assert np.all(d.last_pwm >= d.thrusters.pwm_min) and np.all(d.last_pwm <= d.thrusters.pwm_max)
    # and the attitude is held near level
    assert np.max(np.abs(d.backend.world.plant.eta[3:5])) < np.radians(10)


@pytest.mark.realtime          # the unconfirmed neutral waits out neutral_confirm_timeout_s of wall time
def test_thruster_link_loss_goes_neutral_and_exit_reports_unconfirmed(tmp_path):
    cfg = sim_config(tmp_path)

    async def script(d):
        await arm_and_start(d)
        await until(d, lambda: d.clock.now() - d.t_mission0 > 1.0, 5, "1 s of mission")
        d.thrusters.fail("drop_link")
        await until(d, lambda: fired(d, "thruster_link"), 2.0, "thruster_link failsafe")
        return None

    d, code, _ = fly(cfg, script, tmp_path)
    assert d.action == "neutral" and d.sm.mode == Mode.ABORT
    assert np.allclose(d.last_pwm, d.neutral)
    # the simulated board, like ArduSub's passthrough, holds its last output when the link drops:
    # the daemon cannot confirm neutral and says so in its exit status and log
    assert code == EXIT_NOT_NEUTRAL
    assert not d.neutral_confirmed
    assert any("NOT confirmed" in m for m in log_events(tmp_path))


def test_thruster_link_recovers_and_neutral_is_confirmed(tmp_path):
    cfg = sim_config(tmp_path)

    async def script(d):
        await arm_and_start(d)
        d.thrusters.fail("drop_link")
        await until(d, lambda: fired(d, "thruster_link"), 2.0, "thruster_link failsafe")
        d.thrusters.fail(None)
        t = d.clock.now()
        await until(d, lambda: d.clock.now() > t + 0.3, 1.0, "link back")
        return None

    d, code, _ = fly(cfg, script, tmp_path)
    assert code == EXIT_OK and d.neutral_confirmed
    assert np.allclose(board_output(d), d.neutral)
    # the abort stays in force (neutral) after the link is back: nothing moves until a command
    assert d.sm.mode == Mode.ABORT and d.action == "neutral"


def test_non_finite_imu_data_goes_neutral(tmp_path):
    cfg = sim_config(tmp_path)

    async def script(d):
        await arm_and_start(d)
        await until(d, lambda: d.clock.now() - d.t_mission0 > 0.5, 5, "0.5 s of mission")
        d.attitude.fail("bad_data")
        await until(d, lambda: fired(d, "non_finite"), 1.0, "non_finite failsafe")
        t = d.clock.now()
        await until(d, lambda: d.clock.now() > t + 0.05, 1.0, "after")
        return fired(d, "non_finite")[0]

    d, code, ev = fly(cfg, script, tmp_path)
    assert code == EXIT_OK
    assert "IMU sample" in ev["message"]
    assert d.action == "neutral"
    assert np.allclose(board_output(d), d.neutral)
    assert d.thrusters.rejected_non_finite == 0          # nothing non-finite ever reached the driver


def test_tracking_error_bound_holds(tmp_path):
    cfg = sim_config(tmp_path, failsafe={"tracking_error": {"threshold": 0.02, "window_s": 0.2}})

    async def script(d):
        await arm_and_start(d)
        await until(d, lambda: fired(d, "tracking_error"), 10.0, "tracking_error failsafe")
        return fired(d, "tracking_error")[0]

    d, code, ev = fly(cfg, script, tmp_path)
    assert code == EXIT_OK
    assert "position tracking error" in ev["message"]
    assert d.sm.mode == Mode.ABORT and d.action == "hold"
    held = d.hold_ref[0].copy()
    # holding: the reference no longer moves with the mission
    assert np.allclose(d.reference_at(d.clock.now())[0], held)


@pytest.mark.slow
def test_depth_limit_surfaces(tmp_path):
    # the route is inside the limit (a route beyond it is refused at start: tests/test_hardening_*);
    # the limit then drops below the vehicle's path, as if it sank past it
    cfg = sim_config(tmp_path, mission={"trajectory": "waypoints", "waypoints": np.array([[0.0, 0.0, 0.75, 0.0]]),
                                        "max_speed_m_s": 0.3})

    async def script(d):
        await arm_and_start(d)
        fs = next(f for f in d.failsafes.failsafes if f.cfg.name == "depth_limit")
        fs.cfg = dataclasses.replace(fs.cfg, threshold=0.4)
        await until(d, lambda: fired(d, "depth_limit"), 15.0, "depth_limit failsafe")
        z_fire = d.backend.world.plant.eta[2]
        t = d.clock.now()
        await until(d, lambda: d.clock.now() > t + 4.0, 5.0, "4 s of surfacing")
        return z_fire, d.backend.world.plant.eta[2]

    d, code, (z_fire, z_after) = fly(cfg, script, tmp_path)
    assert code == EXIT_OK
    assert z_fire > 0.4
    assert d.action == "surface"
    assert z_after < z_fire - 0.1           # rising (NED z decreasing)


@pytest.mark.slow
def test_mission_timeout_holds(tmp_path):
    # a waypoint mission that cannot be accepted (radius 1 um): the reference ends, the vehicle is
    # never "there", and the mission times out after duration + margin
    cfg = sim_config(tmp_path, mission={"trajectory": "waypoints", "waypoints": np.array([[0.3, 0.0, 0.0, 0.0]]),
                                        "accept_radius_m": 1e-6, "timeout_margin_s": 1.0, "dwell_s": 0.0})

    async def script(d):
        await arm_and_start(d)
        await until(d, lambda: fired(d, "mission_timeout"), 30.0, "mission_timeout failsafe")
        return fired(d, "mission_timeout")[0], d.clock.now() - d.t_mission0, d.mission_duration_active

    d, code, (ev, t_m, dur) = fly(cfg, script, tmp_path)
    assert code == EXIT_OK
    assert dur + 1.0 <= t_m <= dur + 1.0 + 0.01
    assert d.action == "hold" and d.mission_status == "aborted"


def test_failsafe_disabled_does_nothing(tmp_path):
    cfg = sim_config(tmp_path, failsafe={"stale_position": {"enabled": False}})

    async def script(d):
        await arm_and_start(d)
        d.position.fail("silence")
        t = d.clock.now()
        await until(d, lambda: d.clock.now() > t + 1.0, 2.0, "1 s")
        return None

    d, code, _ = fly(cfg, script, tmp_path)
    assert not fired(d, "stale_position")
    assert "stale_position" not in d.failsafes.health()       # a disabled failsafe is not even reported
    assert code == EXIT_OK


def test_arm_refused_with_unhealthy_sensors(tmp_path):
    cfg = sim_config(tmp_path, attitude={"fail_mode": "silence", "fail_at_s": 0.0})

    async def script(d):
        with pytest.raises(Exception) as ei:
            await d.command("arm", {})
        return str(ei.value)

    d, code, msg = fly(cfg, script, tmp_path)
    assert "not healthy" in msg and "IMU" in msg
    assert d.sm.mode == Mode.IDLE
    assert code == EXIT_OK


def test_failsafe_unit_window_and_resolve():
    from liva_fsw.app.daemon.failsafe import Failsafe, Snapshot, check_stale_imu
    fs = Failsafe(FailsafeConfig("stale_imu", threshold=0.1, window_s=0.5, action="surface"), check_stale_imu)
    s = lambda t, age, mode="mission": Snapshot(t=t, mode=mode, imu_age_s=age, pos_age_s=0, link_ok=True)
    assert fs.update(s(0.0, 0.2)) is None          # hazard seen, window not yet held
    assert fs.update(s(0.4, 0.6)) is None
    ev = fs.update(s(0.5, 0.7))
    assert ev is not None and ev.kind == "triggered" and ev.action == "surface"
    assert fs.update(s(0.6, 0.8)) is None           # acts once
    assert fs.update(s(1.6, 1.8)).kind == "warning"  # rate-limited reminder
    assert fs.update(s(1.7, 0.01)).kind == "resolved"
    assert fs.update(s(1.8, 0.2, mode="idle")) is None  # not live: no action


def test_exception_in_the_loop_ends_neutral_with_error_status(tmp_path):
    from liva_fsw.app.daemon import EXIT_ERROR
    cfg = sim_config(tmp_path)
    d = Daemon(cfg, backend=SimBackend(cfg), log_path=tmp_path / "flight.mcap", quiet=True)
    orig = d.tick
    n = {"k": 0}

    def tick(now, dt):
        n["k"] += 1
        if n["k"] == 1500:
            raise ZeroDivisionError("injected fault in the tick")
        orig(now, dt)

    d.tick = tick

    async def main():
        task = asyncio.create_task(d.run())
        await until_ready(d)
        await arm_and_start(d)
        return await task

    loop = new_event_loop()
    try:
        code = loop.run_until_complete(main())
    finally:
        loop.close()
    assert code == EXIT_ERROR
    assert d.neutral_confirmed and np.allclose(board_output(d), d.neutral)
    msgs = log_events(tmp_path)
    assert any("unhandled exception: ZeroDivisionError" in m for m in msgs)
    assert any("neutral confirmed" in m for m in msgs)
