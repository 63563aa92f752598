"""The daemon and its log (issue 11 "Logs and shutdown"): a full disk for real (a 300 kB tmpfs, or
a file-size limit where mounting is not allowed) keeps the flight going, shows in status and
telemetry, raises an event and never stops the drivers from closing; the metrics come from the
flight itself (``--no-log`` prints them; stopping reads nothing back); ``--quiet`` never hides a
fatal error."""
from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from liva_fsw.app.daemon import Daemon
from liva_fsw.app.daemon.clock import new_event_loop
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.app.daemon.snapshot import telemetry
from liva_fsw.sim.backend import SimBackend

BIN = str(Path(sys.executable).with_name("liva-fsw"))


@contextlib.contextmanager
def tiny_disk(path: Path, size="300k"):
    """A real small filesystem at ``path`` (tmpfs); None when this machine does not allow mounting."""
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if r.returncode != 0:
        yield None
        return
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _cfg(log_dir: Path, duration=8.0):
    cfg = load_daemon_config(None)
    return cfg.with_(mission=dataclasses.replace(cfg.mission, duration_s=duration),
                     telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                     live=dataclasses.replace(cfg.live, enabled=False),
                     log=dataclasses.replace(cfg.log, dir=str(log_dir), fsync=True, flush_interval_s=0.05,
                                             recover_on_start=False))


def _fly(d: Daemon, watch):
    seen = {}

    async def main():
        task = asyncio.create_task(d.run())
        while not task.done():
            watch(d, seen)
            await asyncio.sleep(0.005)
        return await task

    loop = new_event_loop()
    try:
        code = loop.run_until_complete(main())
    finally:
        loop.close()
    return code, seen


@pytest.mark.slow
def test_full_disk_keeps_flying_says_so_and_closes_every_driver(tmp_path):
    with tiny_disk(tmp_path / "disk") as disk:
        if disk is None:
            pytest.skip("mounting a tmpfs is not allowed here (the subprocess test below uses RLIMIT_FSIZE)")
        # on the real-time clock, as on the vehicle: on the fast simulated clock the loop holds
        # the GIL so much that the recorder thread writes little before the end of the flight,
        # and the full disk is then only met at shutdown
        cfg = _cfg(disk, duration=6.0)
        cfg = cfg.with_(sim=dataclasses.replace(cfg.sim, clock="realtime"))
        d = Daemon(cfg, backend=SimBackend(cfg), log_path=disk / "flight.mcap", quiet=True)

        def watch(d, seen):
            if d.log_health_note and "status" not in seen:
                now = d.clock.now()
                seen["status"] = d.status(now)
                seen["telemetry"] = telemetry(d, now)["health"]["log"]
                seen["mode"] = d.sm.mode.value

        code, seen = _fly(d, watch)
    assert code == 0
    assert d.stop_reason == "mission complete" and d.neutral_confirmed     # the mission flew to its end
    st = seen["status"]
    assert st["log"]["ok"] is False and st["log"]["state"] == "failed"
    assert "No space left" in st["log"]["error"] or "Errno 28" in st["log"]["error"]
    assert seen["telemetry"]["ok"] is False
    assert seen["mode"] == "mission"                  # said while flying, not at the end
    assert any(e["kind"] == "log" and e["level"] == "error" and "flight log failed" in e["message"] for e in d.events)
    assert not d.thrusters.is_open and not d.attitude.is_open and not d.position.is_open
    assert d.metrics_list and d.metrics_list[0].final and d.metrics_list[0].complete


@pytest.mark.subprocess
def test_file_size_limit_subprocess_exits_cleanly_with_metrics(tmp_path):
    """The same with the process's file-size limit (EFBIG) instead of a full filesystem: the
    daemon flies on, prints its metrics and the log's failure, exits 0 with neutral confirmed."""
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (250_000, 250_000))

    log = tmp_path / "flight.mcap"
    # chunks closed every 0.05 s of wall time: on the fast clock a chunk's size grows with the
    # loop's speed, and at the shipped 0.5 s the first one alone can pass the 250 kB limit on a
    # fast loop (nothing before the cut to recover, whatever the reader does)
    from liva_fsw.core.config import data_path
    cfg_text = Path(data_path("daemon_sim.toml")).read_text().replace(
        "flush_interval_s = 0.5 ", "flush_interval_s = 0.05")
    assert "flush_interval_s = 0.05" in cfg_text
    cfg_file = tmp_path / "daemon.toml"
    cfg_file.write_text(cfg_text)
    r = subprocess.run([BIN, "run", "--sim", "--config", str(cfg_file), "--duration", "8", "--no-telemetry",
                        "--no-live", "--log", str(log), "--json"],
                       capture_output=True, text=True, timeout=300, preexec_fn=limit)
    assert r.returncode == 0, r.stderr
    met = json.loads(r.stdout)
    assert met["neutral_confirmed"] is True and met["stop_reason"] == "mission complete"
    assert met["log"]["state"] == "failed" and "File too large" in met["log"]["error"]
    assert met["iae"]["x"] > 0 and met["metrics_source"] == "accumulated in flight"
    assert "flight log failed" in r.stderr
    # what reached the disk reads (it is cut short) and recovers
    from liva_fsw.app.log.reader import read_flight
    fl = read_flight(log)
    assert fl.truncated and len(fl.control) > 0


@pytest.mark.subprocess
def test_no_log_prints_the_metrics_of_the_flight(tmp_path):
    common = ["run", "--sim", "--duration", "3", "--no-telemetry", "--no-live", "--json"]
    a = subprocess.run([BIN, *common, "--no-log"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert a.returncode == 0, a.stderr
    b = subprocess.run([BIN, *common, "--log", str(tmp_path / "f.mcap")], capture_output=True, text=True, timeout=300)
    assert b.returncode == 0, b.stderr
    ma, mb = json.loads(a.stdout), json.loads(b.stdout)
    assert ma["file"] is None and ma["log"]["state"] == "off"
    assert ma["iae"] == mb["iae"] and ma["isci"] == mb["isci"] and ma["ivci"] == mb["ivci"]
    assert not list(tmp_path.glob("flightlogs/*.mcap"))
    # the log's own copy of them agrees
    r = subprocess.run([BIN, "log", "metrics", str(tmp_path / "f.mcap"), "--json"], capture_output=True, text=True)
    assert json.loads(r.stdout)["iae"] == mb["iae"]


@pytest.mark.subprocess
def test_quiet_never_hides_a_fatal_error(tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the log directory should be")
    r = subprocess.run([BIN, "run", "--sim", "--duration", "2", "--no-telemetry", "--no-live", "--quiet",
                        "--log", str(blocker / "f.mcap")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1
    assert "unhandled exception" in r.stderr and "not-a-dir" in r.stderr
    assert "neutral PWM" not in r.stderr or "NOT" not in r.stderr


@pytest.mark.slow
def test_stopping_reads_nothing_back(tmp_path, monkeypatch):
    """The metrics are the accumulator's: the log is never read when the daemon stops (a long
    mission's log used to be read whole at exit: 46.8 s for 5 minutes)."""
    import liva_fsw.app.log.reader as reader
    import liva_fsw.app.flightlog as flightlog

    def forbidden(*a, **k):
        raise AssertionError("the log was read back at exit")
    monkeypatch.setattr(reader, "read_flight", forbidden)
    monkeypatch.setattr(flightlog, "read_log", forbidden)
    cfg = _cfg(tmp_path, duration=20.0)
    d = Daemon(cfg, backend=SimBackend(cfg), log_path=tmp_path / "flight.mcap", quiet=True)
    code, _ = _fly(d, lambda d, s: None)
    assert code == 0
    from liva_fsw.app.cli.run import daemon_metrics
    m = daemon_metrics(d)
    assert m["mission_s"] == pytest.approx(20.0, abs=2e-3) and m["iae"]["x"] > 0
    assert m["log"]["state"] == "closed" and m["log"]["ok"]
    monkeypatch.undo()
    assert reader.read_flight(tmp_path / "flight.mcap").metrics["final"][-1] == 1
    assert os.path.getsize(tmp_path / "flight.mcap") > 0
