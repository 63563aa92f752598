"""The tick's cheaper paths keep the old behaviour exactly (issue 13): the failsafes on one
snapshot filled in place, the drivers' sanitize fast path, the telemetry snapshot built off the
loop, and the GIL gate the log and telemetry threads call between pieces of work."""
from __future__ import annotations

import dataclasses
import math
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from liva_fsw.app.daemon.failsafe import (HAZARDS, Failsafe, FailsafeConfig, FailsafeMonitor, Snapshot,
                                          TickSnapshot)
from liva_fsw.app.daemon.gate import DeadlineGate
from liva_fsw.core.ports import ThrusterOutput
from tests.polling import wait_until

# -- failsafes: the monitor on a reused TickSnapshot == the per-hazard update on fresh Snapshots --

_CFGS = {
    "stale_imu": FailsafeConfig("stale_imu", threshold=0.1, window_s=0.02, action="surface"),
    "stale_position": FailsafeConfig("stale_position", threshold=0.5, window_s=0.0, action="hold"),
    "thruster_link": FailsafeConfig("thruster_link", window_s=0.01, action="neutral"),
    "non_finite": FailsafeConfig("non_finite", window_s=0.0, action="neutral"),
    "tracking_error": FailsafeConfig("tracking_error", threshold=1.0, threshold2=0.5, window_s=0.03,
                                     action="surface"),
    "depth_limit": FailsafeConfig("depth_limit", threshold=2.0, window_s=0.0, action="surface"),
    "mission_timeout": FailsafeConfig("mission_timeout", window_s=0.0, action="hold"),
    "loop_stall": FailsafeConfig("loop_stall", threshold=0.5, window_s=0.0, action="hold"),
    "hold_error": FailsafeConfig("hold_error", enabled=False, threshold=0.5, window_s=0.0, action="surface"),
}

_step = st.fixed_dictionaries({
    "mode": st.sampled_from(["idle", "armed", "mission", "abort"]),
    "imu_age_s": st.sampled_from([0.001, 0.05, 0.2, math.inf]),
    "pos_age_s": st.sampled_from([0.01, 0.6, math.inf]),
    "link_ok": st.booleans(),
    "finite_ok": st.sampled_from([True, True, True, False]),
    "pos_error_m": st.sampled_from([0.0, 0.5, 1.5]),
    "att_error_rad": st.sampled_from([0.0, 0.7]),
    "depth_m": st.sampled_from([0.5, 2.5]),
    "mission_elapsed_s": st.sampled_from([0.0, 5.0, 120.0]),
    "loop_gap_s": st.sampled_from([0.001, 0.8]),
    "holding": st.booleans(),
})


@settings(max_examples=150, deadline=None)
@given(st.lists(_step, min_size=1, max_size=60), st.sampled_from([0.001, 0.01, 0.5]))
def test_monitor_on_a_reused_snapshot_fires_as_each_failsafe_on_fresh_ones(steps, dt):
    """Any sequence of hazards: FailsafeMonitor.update on one TickSnapshot filled in place (what
    the daemon does) gives the same events, in the same order, and the same health and counts as
    each Failsafe.update on a fresh frozen Snapshot per tick (the old path)."""
    fast = FailsafeMonitor.from_configs(_CFGS)
    ref = [Failsafe(_CFGS[n], HAZARDS[n]) for n in HAZARDS if n in _CFGS]
    snap = TickSnapshot(t=0.0, mode="boot", imu_age_s=math.inf, pos_age_s=math.inf, link_ok=True)
    for k, s in enumerate(steps):
        t = k * dt
        fields = dict(s, t=t, mission_limit_s=100.0, link_detail="down" if not s["link_ok"] else "",
                      finite_detail="PWM" if not s["finite_ok"] else "")
        for name, v in fields.items():
            setattr(snap, name, v)
        got = [e.as_dict() for e in fast.update(snap)]
        old = Snapshot(**fields)
        want = [e.as_dict() for e in (fs.update(old) for fs in ref) if e is not None]
        assert got == want, (k, s)
        assert fast.health() == {fs.cfg.name: fs.reason for fs in ref if fs.cfg.enabled}
        assert [(f.active, f.count, f.bad_since) for f in fast.failsafes] == \
            [(f.active, f.count, f.bad_since) for f in ref]


def test_tick_snapshot_has_the_snapshot_fields_and_defaults():
    s = TickSnapshot(t=1.0, mode="armed", imu_age_s=0.0, pos_age_s=0.0, link_ok=True)
    for f in dataclasses.fields(Snapshot):
        assert hasattr(s, f.name), f.name
    assert s.finite_ok is True and s.mission_limit_s == math.inf and s.holding is False
    with pytest.raises(AttributeError):
        s.not_a_field = 1           # __slots__: a misspelt field is an error, not a silent new one


# -- sanitize: the fast path == the channel-by-channel rule ------------------------------------

class _Out(ThrusterOutput):
    def _open(self):
        pass

    def _close(self):
        pass

    def _send(self, pwm_us):
        pass


def _reference_sanitize(vals, lo, neutral, hi):
    out, bad, clamped = [], 0, False
    for v, a, n, b in zip(vals, lo, neutral, hi):
        if not math.isfinite(v):
            bad, v = bad + 1, n
        if v < a:
            v, clamped = a, True
        elif v > b:
            v, clamped = b, True
        out.append(v)
    return out, bad, clamped


_pwm = st.one_of(st.floats(1000.0, 2000.0), st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308,
                                                              1100.0, 1900.0, 1119.999, 1880.001]))


@settings(max_examples=300, deadline=None)
@given(st.lists(_pwm, min_size=6, max_size=6), st.sampled_from(["array", "list", "int"]))
def test_sanitize_matches_the_channel_rule(vals, kind):
    """Per-channel bounds (a narrower band on two channels): every input, finite or not, in range
    or not, gives the old rule's output and counters; the caller's array is never changed and the
    result is a fresh float64 array."""
    drv = _Out({"pwm_min_us": [1100, 1120, 1100, 1100, 1100, 1100],
                "pwm_max_us": [1900, 1900, 1880, 1900, 1900, 1900]})
    lo, neutral, hi = drv.pwm_min.tolist(), drv.pwm_neutral.tolist(), drv.pwm_max.tolist()
    want, bad, clamped = _reference_sanitize(vals, lo, neutral, hi)
    arg = np.array(vals) if kind == "array" else list(vals)
    if kind == "int":
        if not all(math.isfinite(v) and abs(v) < 1e9 for v in vals):
            return
        arg = np.array([int(v) for v in vals])
        want, bad, clamped = _reference_sanitize([float(int(v)) for v in vals], lo, neutral, hi)
    before = np.array(arg, dtype=float, copy=True)
    got = drv.sanitize(arg)
    assert got.dtype == np.float64 and got.shape == (6,)
    assert got.tolist() == want
    assert np.all(np.isfinite(got)) and np.all(got >= drv.pwm_min) and np.all(got <= drv.pwm_max)
    assert drv.rejected_non_finite == bad and drv.clamped == (1 if clamped else 0)
    assert got is not arg
    assert np.array_equal(np.asarray(arg, dtype=float), before, equal_nan=True)


def test_sanitize_bounds_are_read_only_and_a_replaced_array_is_seen():
    drv = _Out({})
    with pytest.raises(ValueError):
        drv.pwm_max[0] = 2500.0      # sanitize keeps the bounds as lists: they cannot change in place
    assert drv.sanitize(np.full(6, 1850.0)).tolist() == [1850.0] * 6
    drv.pwm_max = np.full(6, 1800.0)
    assert drv.sanitize(np.full(6, 1850.0)).tolist() == [1800.0] * 6 and drv.clamped == 1
    with pytest.raises(ValueError, match="expected 6 PWM values"):
        drv.sanitize(np.full(5, 1500.0))


# -- the GIL gate ------------------------------------------------------------------------------

def test_gate_lets_a_worker_through_without_a_near_deadline():
    g = DeadlineGate(guard_s=80e-6, after_s=150e-6)
    g.wait()                                   # no deadline published (fast clock, loop stopped)
    g.set_next(time.monotonic() + 10.0)        # far away
    g.wait()
    g.set_next(time.monotonic() - 1.0)         # long past: a late or stopped loop is not waited on
    g.wait()
    assert g.waits == 0 and g.yields == 0


def test_gate_keeps_a_worker_asleep_across_a_near_deadline():
    g = DeadlineGate(guard_s=0.05, after_s=0.02)     # wide, so that the deadline is surely near
    t = time.monotonic() + 0.03
    g.set_next(t)
    g.wait()
    assert time.monotonic() >= t + 0.02 and g.waits == 1 and g.waited_s > 0


def test_gate_worker_gives_way_to_a_pass_and_is_never_starved():
    g = DeadlineGate(yield_s=1e-4, max_yields=1_000_000, max_yield_s=1e6)
    g.in_pass = True
    done = threading.Event()

    def worker():
        g.wait()
        done.set()

    th = threading.Thread(target=worker, daemon=True)
    th.start()
    assert wait_until(lambda: g.yields > 0 or done.is_set())
    assert not done.is_set()                   # held while the pass lasts
    g.in_pass = False
    th.join(5.0)
    assert done.is_set()
    bounded = DeadlineGate(yield_s=1e-5, max_yields=3)
    bounded.in_pass = True                     # a pass that never ends: at most max_yields
    bounded.wait()
    assert bounded.yields == 3
    bounded.clear()
    assert not bounded.in_pass and bounded.deadline == math.inf
    timed = DeadlineGate(yield_s=1e-4, max_yields=1_000_000, max_yield_s=0.01)
    timed.in_pass = True                       # the wall-time bound ends it however many yields
    th = threading.Thread(target=timed.wait, daemon=True)
    th.start()
    th.join(30.0)
    assert not th.is_alive() and 0 < timed.yields < 1_000_000


# -- in the daemon -------------------------------------------------------------------------------

def test_telemetry_capture_keeps_its_tick_while_the_loop_flies_on(tmp_path):
    """The loop takes the tick's values (snapshot.capture) and the publisher thread builds the
    dicts later: the snapshot still shows that tick, not a later one, after 200 more ticks of a
    mission (the tick's arrays are never changed afterwards)."""
    from liva_fsw.app.daemon import snapshot
    from tests.test_daemon_failsafe import arm_and_start, fly, sim_config, until

    cfg = sim_config(tmp_path, duration=5.0)

    async def script(d):
        await arm_and_start(d)
        await until(d, lambda: d.clock.now() - d.t_mission0 > 0.5, 5, "0.5 s of mission")
        now = d.clock.now()
        cap = snapshot.capture(d, now)
        want = (d.last_out.eta_hat.copy(), d.last_ref[0].copy(), d.last_pwm.copy(), d.t_mission_now)
        t0 = d.stats.ticks
        await until(d, lambda: d.stats.ticks > t0 + 200, 2.0, "200 more ticks")
        assert not np.array_equal(d.last_out.eta_hat, want[0])          # the vehicle moved on
        snap = snapshot.telemetry_from(d, cap)
        assert snap["state"]["t"] == now and snap["state"]["mode"] == "mission"
        assert snap["state"]["t_mission"] == want[3]
        assert np.array_equal(snap["state"]["eta_hat"], want[0])
        assert np.array_equal(snap["reference"]["r"], want[1])
        assert np.array_equal(snap["pwm"]["pwm_us"], want[2])
        assert snap["health"]["failsafes"] == d.failsafes.health()
        return True

    d, code, ok = fly(cfg, script, tmp_path)
    assert ok and code == 0
    assert d.gate is not None and not d.gate.in_pass and d.gate.deadline == math.inf   # cleared at the stop


def test_gate_off_flies_the_same(tmp_path):
    """``gil_gate_us = 0``: no gate, the daemon flies and the log is written as before."""
    from tests.test_daemon_failsafe import arm_and_start, fly, sim_config, until

    cfg = sim_config(tmp_path, duration=2.0).with_(gil_gate_us=0.0)

    async def script(d):
        await arm_and_start(d)
        await until(d, lambda: d.clock.now() - d.t_mission0 > 1.0, 5, "1 s of mission")
        return d.stats.ticks

    d, code, ticks = fly(cfg, script, tmp_path)
    assert code == 0 and d.gate is None and ticks > 1000
    from liva_fsw.app.log.reader import read_flight
    assert len(read_flight(tmp_path / "flight.mcap").control) >= ticks


def test_the_control_thread_marks_its_passes_and_publishes_its_next_deadline(tmp_path):
    """On the control thread (a deterministic clock of kind "realtime"): during each pass the
    gate says a pass is in progress, between passes it holds the next deadline on
    CLOCK_MONOTONIC (one period ahead of the pass), and the stop clears it."""
    from tests.test_perf_loop import _daemon, _run
    from liva_fsw.app.daemon import EXIT_OK

    d = _daemon(tmp_path)
    orig = d.tick
    seen = []

    def tick(now, dt):
        before = d.gate.deadline
        seen.append((d.gate.in_pass, before, time.monotonic()))
        orig(now, dt)
        if len(seen) == 40:
            d.request_stop("done")

    d.tick = tick

    async def main():
        return await d.run()

    assert _run(d, main) == EXIT_OK
    assert all(in_pass for in_pass, _, _ in seen)
    # from the second pass on, each pass finds the deadline the previous one published: finite,
    # and later than the one before (CLOCK_MONOTONIC plus the time to the next deadline)
    assert seen[0][1] == math.inf
    published = [t for _, t, _ in seen[1:]]
    assert all(math.isfinite(t) for t in published)
    assert all(b > a for a, b in zip(published, published[1:]))
    assert d.gate.deadline == math.inf and not d.gate.in_pass
