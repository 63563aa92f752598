"""Units of the daemon: config validation, state machine, waypoint reference, flight log format,
sim drivers' timing and failure modes, and the loop's deadline scheduling on the simulated clock."""
from __future__ import annotations

import asyncio
import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from liva_fsw.core.config import ConfigError, data_path
from liva_fsw.app.daemon.config import _is_loopback_endpoint, load_daemon_config
from liva_fsw.app.flightlog import FlightLog, TickRecord, read_log
from liva_fsw.app.daemon.state import Mode, StateMachine, TransitionError
from liva_fsw.core.waypoints import WaypointReference


# ---- config -----------------------------------------------------------------------------------

def write_cfg(tmp_path, edit):
    text = data_path("daemon_sim.toml").read_text()
    text = edit(text)
    p = tmp_path / "d.toml"
    p.write_text(text)
    return p


def test_shipped_sim_config_loads():
    cfg = load_daemon_config(None)
    assert cfg.control_rate_hz == 1000.0 and cfg.controller == "hybrid"
    assert cfg.telemetry.listen == ("tcp/127.0.0.1:7447",) and not cfg.telemetry.multicast_scouting
    assert set(cfg.failsafes) == {"stale_imu", "stale_position", "thruster_link", "non_finite",
                                  "tracking_error", "depth_limit", "mission_timeout", "loop_stall", "hold_error"}


@pytest.mark.parametrize("old,new,key,words", [
    ('control_rate_hz = 1000.0', 'control_rate_hz = -5.0', "daemon.control_rate_hz", "[1, 2000]"),
    ('esc_rate_hz = 1000.0', 'esc_rate_hz = 1500.0', "daemon.esc_rate_hz", "at most the control rate"),
    ('controller = "hybrid"', 'controller = "lqr"', "daemon.controller", "one of pid"),
    ('vehicle_id = "liva1"', 'vehicle_id = "a/b"', "daemon.vehicle_id", "zenoh key chunk"),
    ('listen = ["tcp/127.0.0.1:7447"]', 'listen = ["tcp/0.0.0.0:7447"]', "telemetry.listen[0]", "loopback"),
    ('threshold_s = 0.1', 'threshold_s = "soon"', "failsafe.stale_imu.threshold_s", "a number"),
    ('action = "surface"\n\n[failsafe.stale_position]', 'action = "pray"\n\n[failsafe.stale_position]',
     "failsafe.stale_imu.action", "one of warn, hold, surface, neutral"),
    ('[[[1.0, 0.0, 0.5, 0.0]', '[[[1.0, 0.0, 0.5]', "mission.waypoints[0]", "exactly 4"),
    ('name = "sim"\noptions = { rate_hz = 1000.0, latency_s = 0.0 }\n\n[drivers.position]',
     'name = "nope"\noptions = { rate_hz = 1000.0, latency_s = 0.0 }\n\n[drivers.position]',
     "drivers.attitude.name", "one of"),
    ('flush_interval_s = 0.5', 'flush_interval_s = 5.0', "log.flush_interval_s", "[0.01, 1]"),
])
def test_config_errors_name_file_key_value(tmp_path, old, new, key, words):
    def edit(t):
        if old.startswith("[[["):
            return t.replace("waypoints = [[1.0, 0.0, 0.5, 0.0]", "waypoints = [[1.0, 0.0, 0.5]")
        assert old in t, old
        return t.replace(old, new, 1)
    p = write_cfg(tmp_path, edit)
    with pytest.raises(ConfigError) as ei:
        load_daemon_config(p)
    msg = str(ei.value)
    assert str(p) in msg and key in msg and words in msg, msg


def test_config_unknown_failsafe_and_section(tmp_path):
    p = write_cfg(tmp_path, lambda t: t + "\n[failsafe.low_battery]\nthreshold_v = 14.0\n")
    with pytest.raises(ConfigError, match="failsafe.low_battery"):
        load_daemon_config(p)
    p = write_cfg(tmp_path, lambda t: t + "\n[extras]\na = 1\n")
    with pytest.raises(ConfigError, match="extras"):
        load_daemon_config(p)


def test_loopback_endpoints():
    for ep in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/localhost:7447", "unixsock-stream//tmp/x.sock",
               "tls/127.0.0.1:7447"):
        assert _is_loopback_endpoint(ep), ep
    for ep in ("tcp/0.0.0.0:7447", "tcp/192.168.1.5:7447", "tcp/[::]:7447", "tcp/example.org:7447"):
        assert not _is_loopback_endpoint(ep), ep


# ---- state machine ----------------------------------------------------------------------------

def test_state_machine_paths_and_refusals():
    sm = StateMachine()
    with pytest.raises(TransitionError, match="not allowed in state 'boot'"):
        sm.fire("arm", 0.0)
    sm.fire("booted", 0.0)
    with pytest.raises(TransitionError, match="sensors not healthy.*IMU"):
        sm.fire("arm", 1.0, healthy=False, health_reason="IMU silent")
    assert sm.mode == Mode.IDLE
    sm.fire("arm", 1.0)
    sm.fire("start", 2.0)
    sm.fire("abort", 3.0)
    for ev in ("start", "arm", "complete", "booted"):
        with pytest.raises(TransitionError):
            sm.fire(ev, 4.0)
    assert sm.mode == Mode.ABORT and sm.allowed_events() == ["disarm"]
    sm.fire("disarm", 5.0)
    assert sm.mode == Mode.IDLE and [t.dst for t in sm.history][-1] == Mode.IDLE


# ---- waypoints --------------------------------------------------------------------------------

def test_waypoint_reference_limits_and_endpoints():
    wps = np.array([[2.0, 0.0, 1.0, math.radians(90)], [2.0, 2.0, 1.0, math.radians(-170)]])
    ref = WaypointReference(np.zeros(6), wps, max_speed_m_s=0.5, max_yaw_rate_rad_s=math.radians(20), dwell_s=1.0)
    t = np.linspace(-1, ref.duration + 2, 4001)
    r = np.array([ref.eval(x) for x in t])
    speed = np.linalg.norm(r[:, 1, :3], axis=1)
    assert speed.max() <= 0.5 + 1e-9 and speed.max() > 0.45           # the limit, and it is used
    assert np.abs(r[:, 1, 5]).max() <= math.radians(20) + 1e-9
    end = ref.eval(ref.duration + 5)[0]
    assert np.allclose(end[:5], [2, 2, 1, 0, 0])
    assert math.isclose((end[5] - math.radians(-170)) % (2 * math.pi), 0.0, abs_tol=1e-9) or \
        math.isclose((end[5] - math.radians(-170)) % (2 * math.pi), 2 * math.pi, abs_tol=1e-9)
    assert np.allclose(ref.eval(ref.duration + 5)[1:], 0)
    assert np.allclose(ref.eval(0.0)[0], 0) and np.allclose(ref.eval(0.0)[1:], 0)
    # the second yaw leg goes the short way round (+90 -> -170 is +100 deg, not -260)
    dpsi = np.diff(np.unwrap(r[:, 0, 5]))
    assert dpsi.min() >= -1e-9
    # r_dot and r_ddot are the derivatives of r
    k = 1500
    h = t[1] - t[0]
    assert np.allclose((r[k + 1, 0, :3] - r[k - 1, 0, :3]) / (2 * h), r[k, 1, :3], atol=1e-4)
    assert np.allclose((r[k + 1, 1, :3] - r[k - 1, 1, :3]) / (2 * h), r[k, 2, :3], atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-20, 20)] * 3, st.floats(-math.pi, math.pi)), min_size=1, max_size=5),
       st.floats(0.05, 2.0))
def test_waypoint_reference_is_finite_and_continuous(points, vmax):
    ref = WaypointReference(np.zeros(4), np.array(points), max_speed_m_s=vmax)
    t = np.linspace(0, ref.duration, 500)
    r = np.array([ref.eval(x) for x in t])
    assert np.all(np.isfinite(r))
    assert np.linalg.norm(r[:, 1, :3], axis=1).max() <= vmax + 1e-9
    step = np.abs(np.diff(r[:, 0, :3], axis=0)).max()
    assert step <= vmax * (t[1] - t[0]) + 1e-9


def test_waypoint_reference_rejects_bad_input():
    for bad in (np.zeros((0, 4)), np.zeros((2, 3)), np.array([[np.nan, 0, 0, 0]])):
        with pytest.raises(ValueError):
            WaypointReference(np.zeros(6), bad)
    with pytest.raises(ValueError):
        WaypointReference(np.zeros(6), np.zeros((1, 4)), max_speed_m_s=0.0)


# ---- flight log -------------------------------------------------------------------------------

class _Out:
    def __init__(self, k):
        v = np.arange(6, dtype=float) + k
        self.eta_hat = v
        self.eta_dot_hat = v * 0.1
        self.e = -v
        self.F_hat = v * 2
        self.u = v * 0.01
        self.tau_c = v * 3
        self.thrust_n = v
        self.pwm_us = np.full(6, 1500.0)
        self.saturated = np.zeros(6, bool)
        self.ok = True


def test_flight_log_schemas_and_contents(tmp_path):
    p = tmp_path / "f.mcap"
    log = FlightLog(p, flush_interval_s=0.05, fsync=False, pose_decimation=10, metadata={"controller": "hybrid"})
    for k in range(100):
        ref = np.zeros((3, 6))
        ref[0] = k
        log.tick(TickRecord(k * 1e-3, k * 1e-3, 1e-3, "mission", "", np.full(6, float(k)), _Out(k), ref,
                            np.full(6, 1500.0), np.full(6, 1500.0), 0.001, 0.02, 5e-5, 1e-6,
                            eta_true=np.full(6, float(k))))
    log.event(0.05, "failsafe x triggered", level="warning", name="failsafe")
    log.tick(TickRecord(0.1, 0.1, 1e-3, "mission", "", np.full(6, np.nan), None, np.zeros((3, 6)),
                        np.full(6, 1500.0), None, math.inf, math.inf, 0, 0))
    log.close()
    log.close()                                   # idempotent
    lc = read_log(p)
    assert not lc.truncated and lc.error == ""
    assert lc.schemas == {"/liva/tick": "liva.ControlTick", "/liva/pose": "foxglove.PoseInFrame",
                          "/liva/reference_pose": "foxglove.PoseInFrame", "/liva/events": "foxglove.Log"}
    assert len(lc.ticks) == 101 and lc.ticks[7]["eta_hat"] == list(np.arange(6.0) + 7)
    assert lc.ticks[-1]["eta_meas"] == [None] * 6        # NaN is not JSON: logged as null
    assert lc.events[0]["level"] == 3 and "triggered" in lc.events[0]["message"]
    assert lc.metadata["liva.config"]["controller"] == "hybrid"
    a = lc.arrays()
    assert a["eta_hat"].shape == (101, 6) and np.isnan(a["eta_meas"][-1]).all()
    # the standard reader agrees, with the index written by finish()
    from mcap.reader import make_reader
    with open(p, "rb") as fh:
        r = make_reader(fh)
        # 101 ticks, 1 event, poses every 10th tick (the last tick's estimate is NaN: no vehicle pose)
        assert r.get_summary().statistics.message_count == 101 + 1 + 10 + 11
        poses = [json.loads(m.data) for _, _, m in r.iter_messages(topics=["/liva/pose"])]
    q = poses[0]["pose"]["orientation"]
    assert abs(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 - 1) < 1e-12
    assert poses[0]["frame_id"] == "pool_ned"


def test_flight_log_truncated_file_reads_up_to_last_chunk(tmp_path):
    p = tmp_path / "f.mcap"
    log = FlightLog(p, flush_interval_s=0.05, fsync=False)
    for k in range(50):
        log.tick(TickRecord(k * 1e-3, k * 1e-3, 1e-3, "mission", "", np.zeros(6), _Out(k), np.zeros((3, 6)),
                            np.full(6, 1500.0), None, 0, 0, 0, 0))
    log.close()
    data = p.read_bytes()
    # cut into the summary: the data section is intact
    for cut in (len(data) - 10, len(data) // 2, 20):
        q = tmp_path / f"cut{cut}.mcap"
        q.write_bytes(data[:cut])
        lc = read_log(q)
        assert lc.truncated
        assert all(t["t"] == k * 1e-3 for k, t in enumerate(lc.ticks))   # a prefix, in order
    assert len(read_log(tmp_path / f"cut{len(data) - 10}.mcap").ticks) == 50


# ---- sim drivers ------------------------------------------------------------------------------

def test_sim_driver_timing_and_failures():
    from liva_fsw.sim.twins import SimAttitude, SimPosition, SimThrusters
    from liva_fsw.sim.world import SimWorld
    from liva_fsw.core.vehicle import load_vehicle
    v = load_vehicle()
    w = SimWorld(v, scenario="tracking", seed=1, mission_duration_s=2.0)
    imu = SimAttitude({"rate_hz": 200.0, "latency_s": 0.002}, world=w)
    cam = SimPosition({"rate_hz": 30.0, "latency_s": 0.05}, world=w)
    esc = SimThrusters({"update_rate_hz": 50.0, "latency_s": 0.0}, world=w)
    for d in (imu, cam, esc):
        d.open()
    assert esc.output() is None                     # never sourced: no pulse
    esc.command(np.full(6, 1600.0))
    w.advance_to(0.2)
    s = imu.latest()
    f = cam.latest()
    assert s.t_sensor == pytest.approx(0.195, abs=1e-9) and s.t == pytest.approx(0.197, abs=1e-9)
    assert f.t == pytest.approx(0.1 + 1 / 30, abs=2e-3) and f.t <= 0.15 + 1e-9   # capture time, 50 ms old
    assert np.allclose(esc.output(), 1600.0)
    # ESC applies at its own 50 Hz: a command now appears at the next 20 ms slot
    w.advance_to(0.201)
    esc.command(np.full(6, 1400.0))
    w.advance_to(0.215)
    assert np.allclose(esc.output(), 1600.0)
    w.advance_to(0.221)
    assert np.allclose(esc.output(), 1400.0)
    # failures on demand
    imu.fail("silence")
    w.advance_to(0.23)                                # samples already in flight still arrive
    t_last = imu.latest().t
    w.advance_to(0.4)
    assert imu.latest().t == t_last
    imu.fail("bad_data")
    w.advance_to(0.45)
    assert not np.all(np.isfinite(imu.latest().euler))
    esc.fail("drop_link")
    assert not esc.link_ok()
    esc.command(np.full(6, 1500.0))
    w.advance_to(0.5)
    assert np.allclose(esc.output(), 1400.0)          # the board holds its last output
    esc.fail(None)
    esc.command(np.full(6, 1500.0))
    w.advance_to(0.55)
    assert esc.link_ok() and np.allclose(esc.output(), 1500.0)
    # the driver template method: never a non-finite or out-of-range PWM to the board
    sent = esc.command([np.nan, 3000, 0, 1500, np.inf, -np.inf])
    assert np.all(np.isfinite(sent)) and sent.min() >= esc.pwm_min.min() and sent.max() <= esc.pwm_max.max()


def test_sim_clock_skips_missed_deadlines_without_burst(tmp_path):
    """A tick that blocks for 5 periods: the next deadlines are skipped, not burst through."""
    from liva_fsw.app.daemon import Daemon, new_event_loop
    from liva_fsw.sim.backend import SimBackend
    cfg = load_daemon_config(None)
    cfg = cfg.with_(telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                    log=dataclasses.replace(cfg.log, enabled=False),
                    sim=dataclasses.replace(cfg.sim, auto_arm=False, exit_when_done=False))
    d = Daemon(cfg, backend=SimBackend(cfg), quiet=True, record_timing=True)
    orig_tick = d.tick
    state = {"n": 0, "times": []}

    def tick(now, dt):
        state["n"] += 1
        state["times"].append((now, dt))
        if state["n"] == 30:
            d.backend.world.advance_to(now + 0.005)           # the world moves on while this tick "blocks"
        orig_tick(now, dt)

    d.tick = tick

    async def main():
        task = asyncio.create_task(d.run())
        while state["n"] < 60:
            await asyncio.sleep(0)
        d.request_stop("done")
        return await task

    loop = new_event_loop()
    try:
        assert loop.run_until_complete(main()) == 0
    finally:
        loop.close()
    times = np.array([t for t, _ in state["times"]])
    dts = np.array([dt for _, dt in state["times"]])
    # the next deadline (+1 ms) is found 4 ms late: the 4 deadlines in between are skipped and the
    # tick runs once, at +5 ms, with the measured dt
    assert d.stats.skipped == 4
    k = 30
    assert times[k] - times[k - 1] == pytest.approx(0.005, abs=1e-9)
    assert dts[k] == pytest.approx(0.005, abs=1e-9)
    # no burst: after the gap every interval is one period again, on the absolute grid
    assert np.allclose(np.diff(times[k:]), 0.001, atol=1e-9)
    grid = (times - times[0]) / 0.001
    assert np.allclose(grid, np.round(grid), atol=1e-6)


# ---- backends and the applied command ------------------------------------------------------------

def test_the_vehicle_backend_refuses_a_twin_of_the_simulated_world():
    """The daemon's default backend is the vehicle: a driver that lives in the simulated world
    (needs_world) needs the simulated backend, and the error says so."""
    from liva_fsw.app.daemon import Daemon
    from liva_fsw.core.ports import DriverError
    with pytest.raises(DriverError, match="attitude driver 'sim' lives in a simulated world.*--sim"):
        Daemon(load_daemon_config(None), quiet=True)


def test_sim_backend_builds_a_world_only_for_twins_that_live_in_it():
    from liva_fsw.app.daemon.config import DriverSpec
    from liva_fsw.core.vehicle import load_vehicle
    from liva_fsw.sim.backend import SimBackend
    cfg = load_daemon_config(None)
    b = SimBackend(cfg)
    b.setup(load_vehicle(), mission_duration_s=5.0)
    assert b.world is not None and b.clock_kind == "fast" and b.now() == 0.0
    thr = b.make_driver("thrusters", "sim", {})
    assert thr.world is b.world and thr.clock() == b.now()
    b.advance_to(0.25)
    assert b.now() == pytest.approx(0.25) and thr.clock() == b.now()
    assert np.array_equal(b.true_eta(), b.world.plant.eta)
    # nothing lives in a world: monotonic time, no truth, as on the vehicle
    b = SimBackend(cfg.with_(attitude=DriverSpec("vn100", {"port": "/dev/null"}),
                             position=DriverSpec("camera", {}), thrusters=DriverSpec("sim-bench", {})))
    b.setup(load_vehicle(), mission_duration_s=5.0)
    assert b.world is None and b.clock_kind == "realtime" and b.true_eta() is None
    with pytest.raises(RuntimeError, match="nothing to advance"):
        b.advance_to(1.0)


class _Pipe:
    def __init__(self):
        self.applied = []

    def record_applied(self, t, thrust_n):
        self.applied.append((t, np.asarray(thrust_n).copy()))


def _esc(on_schedule: bool):
    from liva_fsw.core.ports import ThrusterOutput

    class Esc(ThrusterOutput):
        transmits_on_schedule = on_schedule

        def _open(self):
            pass

        def _close(self):
            pass

        def _send(self, pwm_us):
            pass

        def transmit(self, t):                  # the link's own schedule
            self._record_sent(self.last_commanded, t)
    return Esc({"channels": 6})


def test_applied_command_comes_from_sent_at_hand_over_or_the_tick_after_transmission():
    """F_hat's applied command (record_applied) is what the driver reports through sent(): a
    driver that hands commands straight on has it recorded in the same tick; one that transmits on
    its own schedule at the first tick after the transmission; nothing twice."""
    from liva_fsw.app.daemon.output import Output
    table = lambda pwm: np.asarray(pwm) - 1500.0          # noqa: E731 -- PWM -> "thrust"
    pwm = np.full(6, 1600.0)
    # handing over is sending
    pipe = _Pipe()
    out = Output(_esc(False), pipe, table, esc_period=0.02)
    assert out.due(0.0)
    out.send(1.0, pwm)
    assert [t for t, _ in pipe.applied] == [1.0] and np.allclose(pipe.applied[0][1], 100.0)
    assert not out.due(1.01) and out.due(1.02)
    out.record_sent(1.001)
    assert len(pipe.applied) == 1
    # transmitted on the driver's schedule: recorded at the tick that sees it
    pipe = _Pipe()
    esc = _esc(True)
    out = Output(esc, pipe, table, esc_period=0.02)
    out.send(1.0, pwm)
    out.record_sent(1.001)
    assert pipe.applied == []                             # handed over, not yet on the wire
    esc.transmit(1.0015)
    out.record_sent(1.002)
    out.record_sent(1.003)
    assert [t for t, _ in pipe.applied] == [1.002] and np.allclose(pipe.applied[0][1], 100.0)
