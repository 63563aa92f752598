"""Hostile commands over a real zenoh link (issue 11, "Commands over zenoh").

* 1 MB and 50 MB payloads to a real-time daemon in its own process: refused unread (1 MB: an
  error reply naming the size and the limit, not the payload; 50 MB: dropped by the session
  before Python sees it); the daemon's skipped-deadline counter and its RSS (from /proc) do not
  move, and no event carries the payload.  On the old code the payload was parsed and echoed in
  the reply, on stderr, in the log and in 1000 events: RSS +394 MB, 60 % of deadlines skipped.
* a burst of arm/disarm toggles sent without waiting: the rate limit refuses most; the accepted
  ones are applied in the order they were sent (their sequence numbers increase) and every
  accepted toggle is one transition (old code: 773 transitions for 1000 toggles, out of order).
* the intake in-process: size checked before the payload is read, a refused value summarised,
  an out-of-order sequence refused, the queue bounded.
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time

import pytest

from liva_fsw.app.daemon import Daemon, run_daemon
from liva_fsw.app.daemon.commands import CommandError, CommandIntake
from liva_fsw.app.daemon.config import CommandLimits, load_daemon_config
from liva_fsw.app.telemetry import GroundStation
from liva_fsw.sim.backend import SimBackend
from polling import wait_until


def rss_kb(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


@pytest.mark.e2e
@pytest.mark.subprocess
@pytest.mark.realtime
def test_huge_payloads_leave_lateness_and_rss_unchanged(sock_dir):
    ep = f"unixsock-stream/{sock_dir}/z.sock"
    cmd = [sys.executable, "-m", "liva_fsw", "run", "--sim", "--realtime", "--wait-for-gcs", "--stay",
           "--no-log", "--vehicle-id", "big", "--listen", ep]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    gs = None
    try:
        gs = GroundStation("big", (ep,))
        assert wait_until(lambda: gs.alive(timeout=0.5) or proc.poll() is not None, 60), "daemon not up"
        assert proc.poll() is None

        def status():
            time.sleep(0.01)                 # polled inside the daemon's status rate limit (100/s)
            ok, st = gs.request("status")
            assert ok, st
            return st

        # settle: the loop ticks, start-up allocations are done
        assert wait_until(lambda: status()["timing"]["ticks"] > 2000, 30)
        # a baseline: what this (shared, loaded) machine makes the loop skip without any payload
        b0 = status()
        assert wait_until(lambda: status()["timing"]["ticks"] > b0["timing"]["ticks"] + 3000, 60)
        s0 = status()
        base_skip = s0["timing"]["skipped"] - b0["timing"]["skipped"]
        base_frac = base_skip / (base_skip + s0["timing"]["ticks"] - b0["timing"]["ticks"])
        rss0 = rss_kb(proc.pid)
        one_mb = b'{"axis": "x", "gains": {"K_P": "' + b"A" * 1_000_000 + b'"}}'   # the old code echoed it
        ok, reply = gs.request("set_gains", one_mb, timeout=10)
        assert not ok
        assert f"{len(one_mb)} bytes" in reply["error"] and "limit" in reply["error"]
        assert "AAAA" not in reply["error"] and len(json.dumps(reply)) < 400
        fifty_mb = b"[" + b"1," * 25_000_000 + b"1]"
        ok, reply = gs.request("set_gains", fifty_mb, timeout=5)
        assert not ok                        # dropped by the session: no reply at all
        del fifty_mb, one_mb
        s1 = status()                        # the daemon still answers, the loop still ticks
        rss1 = rss_kb(proc.pid)
        assert s1["mode"] == "idle" and s1["timing"]["ticks"] > s0["timing"]["ticks"]
        skipped = s1["timing"]["skipped"] - s0["timing"]["skipped"]
        ticks = s1["timing"]["ticks"] - s0["timing"]["ticks"]
        # old code: 60 % of the deadlines skipped and +394 MB; now what this machine skips anyway
        # (the baseline), and the RSS of a process that never read the payloads
        assert skipped / (ticks + skipped) <= base_frac + 0.25, (skipped, ticks, base_frac)
        assert rss1 - rss0 < 20_000, (rss0, rss1)
        c = s1["commands"]
        assert c["refused"].get("too_large") == 1             # the 1 MB one: refused unread
        assert c["received"] - s0["commands"]["received"] == 2     # the two status calls; 50 MB never arrived
    finally:
        if gs is not None:
            gs.close()
        proc.terminate()
        try:
            out, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
    assert proc.returncode == 0, err
    assert "AAAA" not in err and max((len(x) for x in err.splitlines()), default=0) < 600
    assert "1 too_large" in err                  # counted, summarised once, never echoed


@pytest.fixture
def link(sock_dir):
    ep = f"unixsock-stream/{sock_dir}/z.sock"
    cfg = load_daemon_config(None)
    cfg = cfg.with_(vehicle_id="order",
                    telemetry=dataclasses.replace(cfg.telemetry, listen=(ep,)),
                    sim=dataclasses.replace(cfg.sim, auto_arm=False, exit_when_done=False, clock="realtime"),
                    log=dataclasses.replace(cfg.log, enabled=False))
    d = Daemon(cfg, backend=SimBackend(cfg), quiet=True)
    th = threading.Thread(target=lambda: d.__dict__.__setitem__("code", run_daemon(d)), daemon=True)
    th.start()
    assert wait_until(lambda: (d.ready and d.telemetry is not None) or not th.is_alive(), 30)
    gs = GroundStation("order", (ep,))
    yield d, gs
    gs.close()
    d._loop.call_soon_threadsafe(d.request_stop, "test done")
    th.join(30)
    assert d.code == 0


@pytest.mark.e2e
@pytest.mark.realtime
def test_toggle_burst_applied_in_order_and_rate_limited(link):
    d, gs = link
    assert wait_until(lambda: d.health(d.clock.now())[0], 10)
    replies: list[tuple[int, bool, dict]] = []
    lock = threading.Lock()
    n = 300

    def on_reply(i):
        def cb(ok, reply):
            with lock:
                replies.append((i, ok, reply))
        return cb

    for i in range(n):                       # as fast as zenoh takes them, no waiting
        gs.request_async("arm" if i % 2 == 0 else "disarm", {}, on_reply(i), timeout=10)
    assert wait_until(lambda: len(replies) == n, 30), len(replies)
    accepted = sorted(i for i, ok, _ in replies if ok)
    refused = [r for _, ok, r in replies if not ok]
    limits = d.cfg.telemetry.commands
    assert 0 < len(accepted) <= limits.burst + 10          # the token bucket
    assert any("rate limit" in r["error"] for r in refused)
    # accepted toggles alternate (arm, disarm, arm, ...) in the order they were sent: each one
    # is one transition, none refused for the wrong state
    transitions = [tr for tr in d.sm.history if tr.event in ("arm", "disarm")]
    assert len(transitions) == len(accepted)
    assert [tr.event for tr in transitions] == ["arm" if i % 2 == 0 else "disarm" for i in accepted]
    # every accepted toggle was the opposite of the previous one: an in-order stream
    assert all((b - a) % 2 == 1 for a, b in zip(accepted, accepted[1:]))
    ok, st = gs.request("status")
    assert ok


def test_intake_checks_size_before_reading_and_summarises():
    lim = CommandLimits(max_bytes=1000, rate_hz=1000.0, burst=100, queue=3)
    intake = CommandIntake(lim)
    read = []
    f = intake.submit("arm", lambda: read.append(1) or b"{}", size=10_000_000)
    assert f.done() and not read                               # refused unread
    with pytest.raises(CommandError, match="10000000 bytes is larger than the limit of 1000"):
        f.result()
    big_key = "k" * 900
    f = intake.submit("arm", json.dumps({big_key: 1}).encode(), size=906)
    msg = str(f.exception())
    assert "unknown field" in msg and big_key not in msg and len(msg) < 200
    f = intake.submit("set_gains", json.dumps({"axis": "x", "gains": {"K_P": "9" * 500}}).encode())
    assert "9" * 100 not in str(f.exception())
    # ordering: a sequence number older than one already taken from the same client is refused
    assert not intake.submit("status", b"", client="c1", seq=5).done()
    f = intake.submit("status", b"", client="c1", seq=4)
    with pytest.raises(CommandError, match="out of order"):
        f.result()
    # bounded queue
    for i in range(2):
        intake.submit("status", b"", client="c2", seq=10 + i)
    f = intake.submit("status", b"", client="c2", seq=20)
    with pytest.raises(CommandError, match="waiting"):
        f.result()
    taken = intake.take(10)
    assert [r.seq for r in taken] == [5, 10, 11]               # FIFO
    new, last = intake.new_refusals()
    assert new == {"too_large": 1, "invalid": 2, "order": 1, "busy": 1}


def test_intake_rate_limit_token_bucket():
    t = [0.0]
    intake = CommandIntake(CommandLimits(rate_hz=10.0, burst=5), clock=lambda: t[0])
    ok = [not intake.submit("arm", b"").done() for _ in range(20)]
    assert sum(ok) == 5                                         # the burst
    t[0] += 1.0                                                 # 1 s later: 10 more tokens, capped at the burst
    ok = [not intake.submit("arm", b"").done() for _ in range(20)]
    assert sum(ok) == 5
    # status has its own bucket: a flood of commands does not lock the operator out of status
    assert not intake.submit("status", b"").done()
