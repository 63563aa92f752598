"""The control loop on its own thread (issue 13): absolute deadlines, missed ticks skipped (never
a burst), commands run between ticks on the control thread, every way out through the shut-down
path to neutral, real-time settings that fall back cleanly.  Behaviour only: no timing
thresholds (speed is measured by ``liva-fsw bench loop``)."""
from __future__ import annotations

import asyncio
import dataclasses
import os
import threading
import time

import numpy as np
import pytest

from liva_fsw.app.daemon import EXIT_ERROR, EXIT_OK, CommandError, Daemon, new_event_loop
from liva_fsw.app.daemon.clock import RealClock, realtime_setup
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.core.config import ConfigError


class JumpClock:
    """A clock of kind "realtime" (so the daemon runs its loop on the control thread) over the
    fast simulated world: waiting is advancing the world to the deadline, so the test is
    deterministic and needs no sleeping."""

    kind = "realtime"

    def __init__(self, backend):
        self.backend = backend
        self.now = backend.now
        self.waits = []                 # (thread name, deadline)

    def wait_until(self, t, *, fast=False):
        self.waits.append((threading.current_thread().name, t))
        self.backend.advance_to(t)

    async def sleep_until(self, t, *, fast=False):
        self.backend.advance_to(t)
        await asyncio.sleep(0)


def _daemon(tmp_path, **kw):
    from liva_fsw.sim.backend import SimBackend
    cfg = load_daemon_config(None)
    cfg = cfg.with_(telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                    log=dataclasses.replace(cfg.log, enabled=False),
                    sim=dataclasses.replace(cfg.sim, auto_arm=False, exit_when_done=False), **kw)
    d = Daemon(cfg, backend=SimBackend(cfg), quiet=True, record_timing=True)
    d.clock = JumpClock(d.backend)
    return d


def _run(d, main):
    loop = new_event_loop()
    try:
        return loop.run_until_complete(main())
    finally:
        loop.close()


async def _until(pred, what, limit=20000):
    for _ in range(limit):
        if pred():
            return
        await asyncio.sleep(0.001)
    raise AssertionError(f"never: {what}")


def test_thread_loop_skips_missed_deadlines_without_burst(tmp_path):
    """On the control thread, a tick that blocks for 5 periods: the 4 deadlines in between are
    skipped (counted), the next tick runs once with the measured dt, then the absolute grid."""
    d = _daemon(tmp_path)
    orig = d.tick
    state = {"n": 0, "times": [], "threads": set()}

    def tick(now, dt):
        state["n"] += 1
        state["times"].append((now, dt))
        state["threads"].add(threading.current_thread().name)
        if state["n"] == 30:
            d.backend.world.advance_to(now + 0.005)           # the world moves on while this tick "blocks"
        orig(now, dt)
        if state["n"] == 60:
            d.request_stop("done")                            # from the control thread itself

    d.tick = tick

    async def main():
        return await d.run()

    assert _run(d, main) == EXIT_OK
    assert state["threads"] == {"control"}
    assert {name for name, _ in d.clock.waits} == {"control"}
    times = np.array([t for t, _ in state["times"]])
    dts = np.array([dt for _, dt in state["times"]])
    assert d.stats.skipped == 4
    k = 30
    assert times[k] - times[k - 1] == pytest.approx(0.005, abs=1e-9)
    assert dts[k] == pytest.approx(0.005, abs=1e-9)
    assert np.allclose(np.diff(times[k:]), 0.001, atol=1e-9)
    grid = (times - times[0]) / 0.001
    assert np.allclose(grid, np.round(grid), atol=1e-6)
    assert d.neutral_confirmed


def test_commands_from_other_threads_run_between_ticks_on_the_control_thread(tmp_path):
    """zenoh's threads hand commands to the intake; the control thread runs them between two
    ticks, in order, and the caller gets the reply (or the refusal)."""
    d = _daemon(tmp_path)
    orig_tick, orig_cmd = d.tick, d._run_command
    in_tick = threading.Event()
    seen = []

    def tick(now, dt):
        in_tick.set()
        try:
            orig_tick(now, dt)
        finally:
            in_tick.clear()

    def command(name, req, **kw):
        seen.append((name, threading.current_thread().name, in_tick.is_set()))
        return orig_cmd(name, req, **kw)

    d.tick, d._run_command = tick, command
    replies = {}

    def operator():                      # what Telemetry's queryable callback does
        replies["status"] = d.intake.submit("status", b"{}", client="op").result(timeout=5.0)
        try:
            d.intake.submit("start", b'{"trajectory": "r1"}', client="op").result(timeout=5.0)  # not armed
        except Exception as exc:           # noqa: BLE001 -- the refusal, as zenoh would reply it
            replies["start"] = exc

    async def main():
        task = asyncio.create_task(d.run())
        await _until(lambda: d.ready, "ready")
        th = threading.Thread(target=operator)
        th.start()
        await _until(lambda: not th.is_alive(), "operator done")
        d.request_stop("done")
        return await task

    assert _run(d, main) == EXIT_OK
    assert replies["status"]["mode"] == "idle"
    assert isinstance(replies["start"], Exception)
    assert [n for n, _, _ in seen] == ["status", "start"]
    assert all(th == "control" and not during for _, th, during in seen)


def test_an_exception_on_the_control_thread_ends_in_neutral_with_an_error_exit(tmp_path):
    d = _daemon(tmp_path)
    orig = d.tick
    n = {"k": 0}

    def tick(now, dt):
        n["k"] += 1
        if n["k"] == 25:
            raise RuntimeError("boom in the tick")
        orig(now, dt)

    d.tick = tick

    async def main():
        return await d.run()

    assert _run(d, main) == EXIT_ERROR
    assert "boom in the tick" in (d.stop_reason or "")
    assert d.neutral_confirmed
    assert np.allclose(d.thrusters.output(), d.neutral)
    assert not d._ctl_thread.is_alive()


def test_calls_queued_when_the_loop_stops_are_refused(tmp_path):
    d = _daemon(tmp_path)
    assert d.between_ticks(lambda: 1) is None          # not ticking: the caller runs it itself
    with d._ctl_lock:
        d._ctl_open = True
    fut = d.between_ticks(lambda: 1)
    d._close_calls()
    with pytest.raises(CommandError, match="stopped"):
        fut.result(timeout=1)
    assert d.between_ticks(lambda: 1) is None


def test_realtime_setup_falls_back_with_a_message(monkeypatch):
    def no(*a, **k):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(os, "sched_setscheduler", no)
    monkeypatch.setattr(os, "sched_setaffinity", no)
    notes = []
    th = threading.Thread(target=lambda: notes.extend(realtime_setup(50, (0,))))
    th.start()
    th.join()
    text = "; ".join(notes)
    assert "SCHED_FIFO 50 not permitted" in text and "normal scheduling" in text
    assert "CPU affinity [0] not set" in text


def test_real_clock_waits_to_an_absolute_deadline_on_an_offset_clock():
    """A backend clock offset from CLOCK_MONOTONIC: the wait still ends at (not before) the
    deadline on that clock, whether it sleeps first or only spins."""
    off = 1234.5
    clock = RealClock(lambda: time.monotonic() + off, spin_s=50e-6)
    for d in (0.003, 20e-6, -0.001):
        t = clock.now() + d
        clock.wait_until(t)
        assert clock.now() >= t


def test_daemon_config_realtime_keys_are_validated(tmp_path):
    import re
    f = tmp_path / "d.toml"
    base = open(load_daemon_config(None).file).read()

    def with_(**kv):
        text = base
        for k, v in kv.items():
            text, n = re.subn(rf"(?m)^{k} = .*$", f"{k} = {v}", text)
            assert n == 1, k
        f.write_text(text)
        return f
    cfg = load_daemon_config(with_(rt_priority="30", cpu_affinity="[1]", spin_us="80"))
    assert (cfg.rt_priority, cfg.cpu_affinity, cfg.spin_us) == (30, (1,), 80.0)
    assert load_daemon_config(None).rt_priority == 0 and load_daemon_config(None).cpu_affinity == ()
    for key, bad in (("rt_priority", "120"), ("cpu_affinity", '["a"]'), ("cpu_affinity", "[1.5]"),
                     ("spin_us", "-1")):
        with pytest.raises(ConfigError, match=key):
            load_daemon_config(with_(**{key: bad}))


def test_the_other_threads_get_fifo_below_the_control_thread_and_it_is_undone(tmp_path, monkeypatch):
    """rt_priority on a real-time clock: the main thread (whose policy the log, zenoh and driver
    threads inherit) takes SCHED_FIFO rt_priority - 10 before start-up, and gets its old policy
    back at the end; a fast clock leaves it alone."""
    import liva_fsw.app.daemon.loop as loop_mod
    calls = []
    monkeypatch.setattr(loop_mod, "realtime_setup", lambda prio, cpus: calls.append(("set", prio)) or
                        [f"SCHED_FIFO priority {prio}"])
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: 0)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: "param0")
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, pol, par: calls.append(("restore", pol, par)))
    d = _daemon(tmp_path, rt_priority=50)
    d._rt_process_setup()
    assert calls == [("set", 40)] and d.realtime_notes_process == ["SCHED_FIFO priority 40"]
    d._rt_process_restore()
    assert calls[-1] == ("restore", 0, "param0")
    calls.clear()
    d.clock = type("Fast", (), {"kind": "fast"})()
    d._rt_process_setup()
    d._rt_process_restore()
    assert calls == []
