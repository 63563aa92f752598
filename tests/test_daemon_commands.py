"""Commands over a real zenoh link (unix socket): each bad request gets an error reply saying why
and changes nothing; good ones change the state as asked.  Telemetry and liveliness are seen by a
separate zenoh session."""
from __future__ import annotations

import dataclasses
import json
import threading
import time

import pytest

from liva_fsw.app.daemon import Daemon, run_daemon
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.app.telemetry import GroundStation, parse_request
from liva_fsw.sim.backend import SimBackend
from liva_fsw.core.constants import TRAJECTORIES
from polling import wait_until


@pytest.fixture(scope="module")
def link(sock_dir_module):
    d_tmp = sock_dir_module
    ep = f"unixsock-stream/{d_tmp}/z.sock"
    cfg = load_daemon_config(None)
    cfg = cfg.with_(vehicle_id="cmdtest",
                    telemetry=dataclasses.replace(cfg.telemetry, listen=(ep,), rate_hz=50.0),
                    sim=dataclasses.replace(cfg.sim, auto_arm=False, exit_when_done=False, clock="realtime"),
                    log=dataclasses.replace(cfg.log, dir=str(d_tmp), fsync=False))
    d = Daemon(cfg, backend=SimBackend(cfg), log_path=d_tmp / "flight.mcap", quiet=True)
    th = threading.Thread(target=lambda: d.__dict__.__setitem__("code", run_daemon(d)), daemon=True)
    th.start()
    t_end = time.monotonic() + 30
    while not (d.ready and d.telemetry is not None):
        assert time.monotonic() < t_end, "daemon not ready"
        assert th.is_alive(), "daemon died"
        time.sleep(0.01)
    gs = GroundStation("cmdtest", (ep,))
    yield d, gs
    gs.close()
    d._loop.call_soon_threadsafe(d.request_stop, "test done")
    th.join(30)
    assert d.code == 0 and d.neutral_confirmed


def status(gs):
    ok, st = gs.request("status")
    assert ok, st
    return st


def refused(gs, name, payload, *words):
    before = status(gs)
    ok, reply = gs.request(name, payload)
    assert not ok, reply
    assert reply["ok"] is False and reply["command"] == name
    for w in words:
        assert w in reply["error"], reply["error"]
    after = status(gs)
    for k in ("mode", "action", "gains", "mission"):
        a, b = after[k], before[k]
        if k == "mission":          # mission time runs on; the rest must not change
            a, b = {**a, "t": None}, {**b, "t": None}
        assert a == b, (k, b, a)
    return reply["error"]


@pytest.mark.e2e
@pytest.mark.realtime
def test_liveliness_and_status(link):
    d, gs = link
    assert gs.alive()
    st = status(gs)
    assert st["mode"] == "idle" and st["vehicle_id"] == "cmdtest" and st["healthy"] is True
    assert "arm" in st["allowed"]


@pytest.mark.e2e
@pytest.mark.realtime
def test_malformed_json(link):
    _, gs = link
    refused(gs, "arm", b"{not json", "malformed JSON")
    refused(gs, "set_gains", b'{"axis": "x", "gains": {"K_P": NaN}}', "NaN")


@pytest.mark.e2e
@pytest.mark.realtime
def test_not_an_object_and_unknown_fields(link):
    _, gs = link
    refused(gs, "arm", b"[1, 2]", "JSON object")
    refused(gs, "arm", {"force": True}, "unknown field", "force")
    refused(gs, "status", {"verbose": 1}, "unknown field")


@pytest.mark.e2e
@pytest.mark.realtime
def test_wrong_types(link):
    _, gs = link
    refused(gs, "set_gains", {"axis": 3, "gains": {"K_P": 1.0}}, "axis must be a string")
    refused(gs, "set_gains", {"axis": "x", "gains": {"K_P": "big"}}, "finite number")
    refused(gs, "set_gains", {"axis": "x", "gains": {"K_P": True}}, "finite number")
    refused(gs, "abort", {"action": 7}, "action")


@pytest.mark.e2e
@pytest.mark.realtime
def test_out_of_range_and_unknown_gains(link):
    _, gs = link
    refused(gs, "set_gains", {"axis": "x", "gains": {"K_P": 1e9}}, "outside")
    refused(gs, "set_gains", {"axis": "x", "gains": {"K_P": -1.0}}, "outside")
    refused(gs, "set_gains", {"axis": "q", "gains": {"K_P": 1.0}}, "unknown axis")
    refused(gs, "set_gains", {"axis": "x", "gains": {"K_Z": 1.0}}, "unknown gain")
    # atomic over axes: one bad axis and nothing changes on the good one either
    refused(gs, "set_gains", {"gains": {"y": {"K_P": 2.0}, "z": {"K_P": 1e9}}}, "outside")


@pytest.mark.e2e
@pytest.mark.realtime
def test_wrong_state(link):
    _, gs = link
    refused(gs, "start", {}, "not allowed in state 'idle'")
    refused(gs, "disarm", {}, "not allowed in state 'idle'")
    refused(gs, "abort", {}, "not allowed in state 'idle'")


@pytest.mark.e2e
@pytest.mark.realtime
def test_good_commands_and_telemetry(link):
    d, gs = link
    got = {}
    ev = threading.Event()

    def cb(topic, msg):
        got.setdefault(topic, []).append(msg)
        if {"state", "timing", "pwm", "health", "error", "F_hat", "effort", "reference"} <= set(got):
            ev.set()

    gs.subscribe(cb)
    assert ev.wait(10), sorted(got)
    assert got["timing"][-1]["ticks"] > 0
    assert len(got["pwm"][-1]["pwm_us"]) == 6

    x_kp = status(gs)["gains"]["x"]["K_P"]
    ok, reply = gs.request("set_gains", {"axis": "x", "gains": {"K_P": x_kp * 1.1}})
    assert ok and abs(reply["gains"]["x"]["K_P"] - x_kp * 1.1) < 1e-12
    assert abs(d.gains.get("x", "K_P") - x_kp * 1.1) < 1e-12
    ok, reply = gs.request("set_gains", {"axis": "x", "gains": {"K_P": x_kp}})
    assert ok

    ok, reply = gs.request("arm")
    assert ok and reply["mode"] == "armed"
    refused(gs, "arm", {}, "not allowed in state 'armed'")
    refused(gs, "start", {"trajectory": "spiral"}, "one of " + ", ".join(TRAJECTORIES))
    refused(gs, "start", {"duration_s": "ten"}, "finite number")
    refused(gs, "start", {"duration_s": -5}, "outside")
    refused(gs, "start", {"trajectory": "waypoints", "waypoints": [[1, 2, 3]]}, "waypoints[0]")
    ok, reply = gs.request("start", {"trajectory": "waypoints", "waypoints": [[0.2, 0.0, 0.1, 10.0]]})
    assert ok and reply["mode"] == "mission" and reply["trajectory"] == "waypoints"
    refused(gs, "abort", {"action": "explode"}, "one of neutral, surface, hold")
    ok, reply = gs.request("abort", {"action": "hold"})
    assert ok and reply["mode"] == "abort" and reply["action"] == "hold"
    events = [m for m in got.get("event", []) if m.get("kind") == "transition"]
    assert any(m["dst"] == "mission" for m in events)
    ok, reply = gs.request("disarm")
    assert ok and reply["mode"] == "idle"
    assert wait_until(lambda: status(gs)["pwm_us"] == d.neutral.tolist()), status(gs)["pwm_us"]


def test_parse_request_unit():
    assert parse_request(b"") == {} and parse_request(b"  ") == {}
    assert parse_request(b'{"a": 1}') == {"a": 1}
    for bad in (b"\xff\xfe", b"{", b"3", b'"s"', b"Infinity", b'{"a": -Infinity}'):
        with pytest.raises(ValueError):
            parse_request(bad)
    json.dumps(parse_request(b'{"x": [1, 2]}'))
