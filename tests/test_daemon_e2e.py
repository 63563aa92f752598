"""End to end, in separate processes: the daemon on the simulated backend (``liva-fsw run --sim``),
an operator process sending arm and start over zenoh (``liva-fsw gcs``), another process
receiving telemetry (``liva-fsw gcs watch``); the flight ends, and the metrics of its log agree with
``liva-fsw sim`` for the same scenario and seed.  Also: SIGTERM mid-mission ends with neutral PWM
confirmed and a complete log; SIGKILL leaves a log that reads and recovers.

All zenoh traffic is on a unix socket in a temporary directory; the simulated clock runs faster
than real time during the mission (``--fast``), so a 10 s mission takes a few seconds.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from liva_fsw.app.flightlog import read_log, recover
from polling import wait_until

pytestmark = [pytest.mark.subprocess, pytest.mark.e2e]

BIN = str(Path(sys.executable).with_name("liva-fsw"))


def liva(*args, **kw):
    return subprocess.run([BIN, *args], capture_output=True, text=True, timeout=120, **kw)


def start_daemon(tmp: Path, *extra: str, vehicle="e2e"):
    ep = f"unixsock-stream/{tmp}/z.sock"
    log = tmp / "flight.mcap"
    p = subprocess.Popen([BIN, "run", "--sim", "--listen", ep, "--vehicle-id", vehicle, "--log", str(log),
                          "--json", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return p, ep, log


def wait_ready(ep: str, vehicle="e2e", proc=None, timeout=60.0) -> dict:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"daemon exited early: {proc.stderr.read()}")
        r = liva("gcs", "--vehicle", vehicle, "--connect", ep, "--timeout", "1", "status")
        if r.returncode == 0:
            st = json.loads(r.stdout)
            if st["mode"] == "idle" and st["healthy"]:
                return st
        time.sleep(0.2)
    raise AssertionError("daemon never became ready")


def mission_ran(ep: str, t_s: float, vehicle="e2e", timeout=60.0) -> bool:
    """Wait until the daemon's telemetry says its mission has run ``t_s`` seconds (its clock)."""
    from liva_fsw.app.telemetry import GroundStation
    reached = threading.Event()

    def cb(topic, msg):
        if (msg.get("t_mission") or -1.0) >= t_s:
            reached.set()
    gs = GroundStation(vehicle, (ep,))
    try:
        gs.subscribe(cb, topics=["state"])
        return reached.wait(timeout)
    finally:
        gs.close()


def read_lines(proc) -> tuple[list[str], threading.Thread]:
    """The lines ``proc`` prints, collected as they come, and the thread that reads them."""
    lines: list[str] = []

    def reader():
        for line in proc.stdout:
            lines.append(line)
    th = threading.Thread(target=reader, daemon=True)
    th.start()
    return lines, th


@pytest.fixture
def tmp(sock_dir):
    return sock_dir                                   # short path: AF_UNIX names are <= 107 bytes


def test_end_to_end_flight_matches_sim(tmp):
    daemon, ep, log = start_daemon(tmp, "--duration", "10", "--wait-for-gcs", "--fast")
    try:
        wait_ready(ep, proc=daemon)
        watcher = subprocess.Popen([BIN, "gcs", "--vehicle", "e2e", "--connect", ep, "watch",
                                    "--topics", "state,timing,event", "--until-gone", "--seconds", "90"],
                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        w_lines, w_reader = read_lines(watcher)
        # the subscriber has joined once the idle daemon's telemetry reaches it
        assert wait_until(lambda: watcher.poll() is not None
                          or any(json.loads(x)["topic"] in ("state", "timing") for x in list(w_lines)), 60)
        assert watcher.poll() is None, "the watcher exited before it saw any telemetry"
        r = liva("gcs", "--vehicle", "e2e", "--connect", ep, "arm")
        assert r.returncode == 0, r.stdout + r.stderr
        assert json.loads(r.stdout)["mode"] == "armed"
        r = liva("gcs", "--vehicle", "e2e", "--connect", ep, "start")
        assert r.returncode == 0, r.stdout + r.stderr
        assert json.loads(r.stdout)["duration_s"] == 10.0
        out, err = daemon.communicate(timeout=120)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == 0, err
    met = json.loads(out)
    assert met["neutral_confirmed"] is True and met["stop_reason"] == "mission complete"
    watcher.wait(timeout=90)
    w_reader.join(30)
    lines = [json.loads(x) for x in w_lines if x.strip()]
    topics = {x["topic"] for x in lines}
    assert {"state", "timing", "event"} <= topics
    presence = [x["alive"] for x in lines if x["topic"] == "presence"]
    assert presence[0] is True and presence[-1] is False      # liveliness: up, then gone at exit
    modes = {x["mode"] for x in lines if x["topic"] == "state"}
    assert "mission" in modes
    assert any(x.get("kind") == "transition" and x.get("dst") == "mission" for x in lines if x["topic"] == "event")

    # the log's metrics against `liva-fsw sim` for the same scenario and seed
    r = liva("log", "metrics", str(log), "--json")
    assert r.returncode == 0, r.stderr
    from_log = json.loads(r.stdout)
    assert from_log["error_source"].startswith("true state")
    assert abs(from_log["mission_s"] - 10.0) < 1e-6
    r = liva("sim", "--scenario", "tracking", "--controller", "hybrid", "--seed", "1", "--duration", "10",
             "--json", "--quiet")
    assert r.returncode == 0, r.stderr
    ref = json.loads(r.stdout)["tracking"]["hybrid"]
    for key in ("iae", "itae"):
        for axis, v in ref[key].items():
            assert from_log[key][axis] == pytest.approx(v, rel=0.02, abs=1e-4), (key, axis)
    assert from_log["isci"] == pytest.approx(ref["isci"], rel=0.02)
    assert from_log["ivci"] == pytest.approx(ref["ivci"], rel=0.05)

    # and the Figures 9-12 style plots from the same log
    r = liva("log", "plot", str(log), "--out", str(tmp / "plots"))
    assert r.returncode == 0, r.stderr
    pngs = sorted(Path(x).name for x in r.stdout.split())
    assert pngs == ["axes.png", "control_inputs.png", "pwm_chatter.png", "scene_flown_path.png", "scene_pool.png",
                    "scene_reference_path.png", "scene_tf.png", "tracking_errors.png", "trajectory_3d.png"]
    assert all((tmp / "plots" / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in pngs)


@pytest.mark.realtime
def test_sigterm_mid_mission_neutral_and_complete_log(tmp):
    daemon, ep, log = start_daemon(tmp, "--duration", "100", "--realtime")
    try:
        t_end = time.monotonic() + 60
        while True:
            line = daemon.stderr.readline()
            assert line, "daemon exited before the mission started"
            if "armed -> mission" in line:
                break
            assert time.monotonic() < t_end
        assert mission_ran(ep, 1.5), "the mission never reached 1.5 s"
        daemon.send_signal(signal.SIGTERM)
        out, err = daemon.communicate(timeout=60)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == 0, err
    assert "neutral PWM confirmed" in err
    lc = read_log(log)
    assert not lc.truncated, lc.error
    msgs = [e["message"] for e in lc.events]
    assert any("exit: SIGTERM" in m and "neutral confirmed" in m for m in msgs), msgs[-5:]
    mission = [k for k in lc.ticks if k["mode"] == "mission"]
    assert len(mission) > 500
    met = json.loads(out)                       # the partial mission's metrics were printed
    assert met["stop_reason"] == "SIGTERM" and met["neutral_confirmed"] is True


@pytest.mark.realtime
def test_sigkill_leaves_readable_recoverable_log(tmp):
    daemon, ep, log = start_daemon(tmp, "--duration", "100", "--realtime")
    try:
        t_end = time.monotonic() + 60
        while True:
            line = daemon.stderr.readline()
            assert line, "daemon exited before the mission started"
            if "armed -> mission" in line:
                t_mission_wall = time.monotonic()
                break
            assert time.monotonic() < t_end
        assert mission_ran(ep, 2.5), "the mission never reached 2.5 s"
        t_kill_wall = time.monotonic()
        os.kill(daemon.pid, signal.SIGKILL)
        daemon.wait(30)
    finally:
        if daemon.poll() is None:
            daemon.kill()
    assert daemon.returncode == -signal.SIGKILL
    lc = read_log(log)
    assert lc.truncated                          # no summary: the process never finished it
    mission = [k for k in lc.ticks if k["mode"] == "mission"]
    assert len(mission) > 500                    # the flushed chunks are all there
    t = [k["t"] for k in lc.ticks]
    assert all(b > a for a, b in zip(t, t[1:]))  # intact, in order
    # "a SIGKILL loses at most the last second": the realtime clock runs with the wall clock,
    # so the log must reach to within 1 s of the kill (flushes every 0.5 s by design)
    logged_mission_s = mission[-1]["t"] - mission[0]["t"]
    assert logged_mission_s >= (t_kill_wall - t_mission_wall) - 1.0, (logged_mission_s, t_kill_wall - t_mission_wall)
    r = liva("log", "metrics", str(log))          # metrics straight from the cut-short log
    assert r.returncode == 0, r.stderr
    assert "[log cut short]" in r.stdout and "up to t_mission" in r.stdout
    assert f"liva-fsw log recover {log}" in r.stderr     # where a user looks: how to recover it
    fixed = tmp / "fixed.mcap"
    recover(log, fixed)
    from mcap.reader import make_reader
    with open(fixed, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count >= len(lc.ticks)
        n = sum(1 for _ in reader.iter_messages(topics=["/liva/control"]))
    assert n == len(lc.ticks)
    # the next start of the daemon recovers the cut log of its log directory by itself
    r = liva("run", "--sim", "--duration", "1", "--no-telemetry", "--log", str(tmp / "next.mcap"), "--json")
    assert r.returncode == 0, r.stderr
    assert f"recovered the cut-short flight log {log}" in r.stderr
    with open(log, "rb") as fh:
        reader = make_reader(fh)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages(topics=["/liva/control"])) == len(lc.ticks)
