"""The PM QoS CPU latency request the daemon holds on a real-time clock (clock.CpuLatencyRequest,
``[daemon] cpu_latency_us``): what it writes and when it lets go, what it says when the device
cannot be had, and that the daemon takes it only where it flies on wall-clock time."""
from __future__ import annotations

import os
import re
import struct
from pathlib import Path

import pytest

from liva_fsw.app.daemon.clock import CPU_LATENCY_DEVICE, CpuLatencyRequest
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.core.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def test_the_request_writes_a_native_32_bit_value_and_holds_the_file_until_closed(tmp_path):
    dev = tmp_path / "cpu_dma_latency"          # a regular file stands in for the misc device
    dev.write_bytes(b"")
    before = _fds()
    req = CpuLatencyRequest(0, path=str(dev))
    note = req.open()
    assert note == f"CPU latency request 0 us ({dev})"
    assert dev.read_bytes() == struct.pack("=i", 0)      # the kernel takes a binary s32
    assert req.fd is not None and len(_fds() - before) == 1
    assert req.open().endswith("held (" + str(dev) + ")")  # a second open keeps the one request
    req.close()
    assert req.fd is None and _fds() == before            # closing is what withdraws it
    req.close()                                            # twice is harmless
    with CpuLatencyRequest(25, path=str(dev)) as r:
        assert r.fd is not None and dev.read_bytes()[-4:] == struct.pack("=i", 25)
    assert r.fd is None


def test_a_device_that_cannot_be_opened_is_a_note_never_an_error(tmp_path):
    req = CpuLatencyRequest(0, path=str(tmp_path / "missing" / "cpu_dma_latency"))
    note = req.open()
    assert req.fd is None
    assert note.startswith("CPU latency request 0 us not made (") and "No such file" in note
    ro = tmp_path / "ro"
    ro.write_bytes(b"")
    ro.chmod(0o400)
    if os.geteuid() != 0:                       # (root opens a 0400 file for writing anyway)
        assert "not made" in CpuLatencyRequest(0, path=str(ro)).open()


def test_the_config_key_is_validated_and_defaults_to_zero(tmp_path):
    base = open(load_daemon_config(None).file).read()
    assert load_daemon_config(None).cpu_latency_us == 0
    f = tmp_path / "d.toml"
    for good, want in (("-1", -1), ("50", 50)):
        f.write_text(re.sub(r"(?m)^cpu_latency_us = .*$", f"cpu_latency_us = {good}", base))
        assert load_daemon_config(f).cpu_latency_us == want
    for bad in ("-2", "1.5", '"zero"', "1000000"):
        f.write_text(re.sub(r"(?m)^cpu_latency_us = .*$", f"cpu_latency_us = {bad}", base))
        with pytest.raises(ConfigError, match="cpu_latency_us"):
            load_daemon_config(f)


def test_the_daemon_takes_it_on_a_real_time_clock_only_and_gives_it_back(tmp_path, monkeypatch):
    import dataclasses

    import liva_fsw.app.daemon.loop as loop_mod
    from liva_fsw.app.daemon import Daemon
    from liva_fsw.sim.backend import SimBackend
    dev = tmp_path / "dev"
    dev.write_bytes(b"")
    made = []

    class Req(CpuLatencyRequest):
        def __init__(self, us):
            super().__init__(us, path=str(dev))
            made.append(self)
    monkeypatch.setattr(loop_mod, "CpuLatencyRequest", Req)
    cfg = load_daemon_config(None)
    cfg = cfg.with_(telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                    log=dataclasses.replace(cfg.log, enabled=False))
    d = Daemon(cfg, backend=SimBackend(cfg), quiet=True)
    assert d.clock.kind == "fast"
    d._cpu_latency_setup()
    assert made == [] and d.cpu_latency_note == ""        # a fast clock never sleeps: nothing to hold
    d.clock = type("RT", (), {"kind": "realtime"})()
    d._cpu_latency_setup()
    assert len(made) == 1 and made[0].fd is not None and d.cpu_latency_note.startswith("CPU latency request 0 us")
    d._rt_process_restore()                                # the shut-down's last step lets go
    assert made[0].fd is None
    d.cfg = dataclasses.replace(d.cfg, cpu_latency_us=-1)
    d._cpu_latency_setup()
    assert len(made) == 1                                  # -1: the machine's setting is left alone


def test_the_unit_and_the_udev_rule_give_the_service_the_device():
    unit = (ROOT / "systemd" / "liva-fsw.service").read_text()
    assert f"DeviceAllow={CPU_LATENCY_DEVICE} rw" in unit
    rule = (ROOT / "systemd" / "99-liva-fsw.rules").read_text()
    assert re.search(r'KERNEL=="cpu_dma_latency".*GROUP="liva".*MODE="0660"', rule)
    group = re.search(r"(?m)^Group=(\S+)", unit).group(1)
    assert f'GROUP="{group}"' in rule


def test_the_other_threads_are_kept_off_the_control_cpus_and_given_back():
    """clock.OthersOff, from a thread pinned to one CPU: every other thread of the process goes to
    the remaining CPUs (a thread started afterwards inherits that), and restore() gives each its
    old set back.  Needs two CPUs."""
    import threading

    from liva_fsw.app.daemon.clock import OthersOff
    cpus = sorted(os.sched_getaffinity(os.getpid()))
    assert OthersOff(()).note == "" and OthersOff(set(cpus)).note.startswith("other threads left on all CPUs")
    if len(cpus) < 2:                          # one CPU: nowhere to move them, which the note says
        return
    ctl = {cpus[-1]}
    rest = set(cpus) - ctl
    parked = threading.Event()
    stop = threading.Event()
    tids = {}

    def other():
        tids["other"] = threading.get_native_id()
        parked.set()
        stop.wait(30)

    th = threading.Thread(target=other, daemon=True)
    th.start()
    parked.wait(10)
    before = os.sched_getaffinity(tids["other"])
    out = {}

    def control():
        os.sched_setaffinity(0, ctl)
        o = OthersOff(ctl)
        out["note"] = o.note
        out["main"] = os.sched_getaffinity(os.getpid())
        out["other"] = os.sched_getaffinity(tids["other"])
        out["self"] = os.sched_getaffinity(0)
        o.restore()
        out["main_after"] = os.sched_getaffinity(os.getpid())
        out["other_after"] = os.sched_getaffinity(tids["other"])

    c = threading.Thread(target=control)
    c.start()
    c.join(30)
    stop.set()
    th.join(10)
    assert out["note"].startswith("other threads (") and f"on CPUs {sorted(rest)}" in out["note"]
    assert out["main"] == rest and out["other"] == rest and out["self"] == ctl
    assert out["main_after"] == set(cpus) and out["other_after"] == before
