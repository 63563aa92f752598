"""The secure remote mode and ``allow_remote = false`` (issue 11, "No authorisation").

* ``liva-fsw gcs keys DIR`` makes the CA, the vehicle / operator / observer certificates and the
  zenoh files; a daemon with ``[telemetry] secure = DIR`` on a tls/ endpoint: the operator gets
  status and can arm; the observer gets status and telemetry but cannot arm (zenoh's access
  control drops its query: no reply, the vehicle stays idle); a peer without a client
  certificate, or with plain TCP, gets nothing.  Before: any local user could arm, and mTLS + ACL
  worked only through hand-written JSON5.
* ``allow_remote = false`` refuses a zenoh JSON5 file or ``[telemetry.zenoh]`` overrides that
  listen beyond loopback, multicast scouting switched on by an override, and MAVLink URLs that
  listen beyond loopback (udpin:0.0.0.0, udp:, tcpin:), at load and at ``--check``.  Before, all
  of these passed ``--check`` and a LAN client could arm the vehicle.
"""
from __future__ import annotations

import socket
import threading
import time

import pytest

from liva_fsw.app.cli import main as cli_main
from liva_fsw.app.daemon import Daemon, run_daemon
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.app.security import role_config_file
from liva_fsw.app.telemetry import GroundStation
from liva_fsw.core.config import ConfigError, data_path
from liva_fsw.sim.backend import SimBackend
from polling import wait_until


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def sim_text(**repl) -> str:
    text = data_path("daemon_sim.toml").read_text()
    text = text.replace("auto_arm = true", "auto_arm = false").replace("exit_when_done = true", "exit_when_done = false")
    for a, b in repl.items():
        assert a in text, a
        text = text.replace(a, b)
    return text


@pytest.mark.e2e
@pytest.mark.realtime
def test_secure_mode_operator_observer_stranger(tmp_path, capsys):
    keys = tmp_path / "keys"
    assert cli_main(["gcs", "keys", str(keys), "--vehicle-id", "sec"]) == 0
    for f in ("ca.pem", "vehicle.pem", "vehicle.key", "operator.pem", "observer.key", "vehicle.json5", "operator.json5"):
        assert (keys / f).is_file(), f
    assert (keys / "operator.key").stat().st_mode & 0o077 == 0          # private keys: owner only
    port = free_port()
    text = sim_text(**{'listen = ["tcp/127.0.0.1:7447"]': f'listen = ["tls/localhost:{port}"]',
                       'vehicle_id = "liva1"': 'vehicle_id = "sec"',
                       'zenoh_config_file = ""': f'secure = "{keys}"'})
    text = text.replace('clock = "fast"', 'clock = "realtime"')
    (tmp_path / "daemon.toml").write_text(text)
    cfg = load_daemon_config(tmp_path / "daemon.toml")
    assert cfg.telemetry.secure == str(keys) and cfg.telemetry.zenoh_config_file.endswith("vehicle.json5")
    cfg = cfg.with_(log=cfg.log.__class__(enabled=False))
    d = Daemon(cfg, backend=SimBackend(cfg), quiet=True)
    th = threading.Thread(target=lambda: d.__dict__.__setitem__("code", run_daemon(d)), daemon=True)
    th.start()
    assert wait_until(lambda: (d.ready and d.telemetry is not None) or not th.is_alive(), 30)
    ep = (f"tls/localhost:{port}",)
    operator = GroundStation("sec", ep, config_file=str(role_config_file(keys, "operator")))
    observer = GroundStation("sec", ep, config_file=str(role_config_file(keys, "observer")))
    no_cert = GroundStation("sec", ep, overrides={"transport/link/tls/root_ca_certificate": str(keys / "ca.pem")})
    plain = GroundStation("sec", (f"tcp/127.0.0.1:{port}",))
    try:
        assert wait_until(lambda: d.health(d.clock.now())[0], 10)
        ok, st = operator.request("status")
        assert ok and st["vehicle_id"] == "sec" and st["mode"] == "idle"
        ok, st = observer.request("status")
        assert ok and st["mode"] == "idle"
        seen = threading.Event()
        observer.subscribe(lambda topic, msg: seen.set(), topics=("state",))
        assert seen.wait(10), "the observer sees telemetry"
        assert observer.alive()
        ok, reply = observer.request("arm", timeout=2)
        assert not ok and "no reply" in reply["error"]
        ok, reply = observer.request("set_gains", {"axis": "x", "gains": {"K_P": 7.0}}, timeout=2)
        assert not ok
        assert d.sm.mode.value == "idle"
        for stranger in (no_cert, plain):
            ok, reply = stranger.request("status", timeout=2)
            assert not ok and "no reply" in reply["error"]
            ok, reply = stranger.request("arm", timeout=2)
            assert not ok
        assert d.sm.mode.value == "idle"
        ok, reply = operator.request("arm")
        assert ok and reply["mode"] == "armed"
        ok, reply = operator.request("disarm")
        assert ok and reply["mode"] == "idle"
    finally:
        for g in (operator, observer, no_cert, plain):
            g.close()
        d._loop.call_soon_threadsafe(d.request_stop, "test done")
        th.join(30)
    assert d.code == 0


def test_secure_needs_tls_endpoints_and_keys(tmp_path):
    keys = tmp_path / "keys"
    assert cli_main(["gcs", "keys", str(keys)]) == 0
    (tmp_path / "a.toml").write_text(sim_text(**{'zenoh_config_file = ""': f'secure = "{keys}"'}))
    with pytest.raises(ConfigError, match=r"telemetry\.listen\[0\] = 'tcp/127\.0\.0\.1:7447': a tls/ endpoint"):
        load_daemon_config(tmp_path / "a.toml")
    (tmp_path / "b.toml").write_text(sim_text(**{'zenoh_config_file = ""': f'secure = "{tmp_path / "nokeys"}"'}))
    with pytest.raises(ConfigError, match=r"telemetry\.secure = .*gcs keys"):
        load_daemon_config(tmp_path / "b.toml")
    assert cli_main(["gcs", "keys", str(keys)]) == 2          # not empty: no silent overwrite


ZENOH_FILE_LAN = '{ listen: { endpoints: ["tcp/0.0.0.0:7447"] } }'


@pytest.mark.parametrize("case,extra,where", [
    ("override listen", '\n[telemetry.zenoh]\n"listen/endpoints" = ["tcp/0.0.0.0:7450"]\n', r"telemetry\.listen\[0\] = 'tcp/0\.0\.0\.0:7450'"),
    ("override connect", '\n[telemetry.zenoh]\n"connect/endpoints" = ["tcp/192.168.1.20:7447"]\n', r"telemetry\.connect\[0\]"),
    ("override table", '\n[telemetry.zenoh]\n"listen" = { endpoints = ["udp/[::]:7447"] }\n', r"telemetry\.listen\[0\] = 'udp/\[::\]:7447'"),
    ("override scouting", '\n[telemetry.zenoh]\n"scouting/multicast/enabled" = true\n', r"telemetry\.multicast_scouting"),
])
def test_allow_remote_false_refuses_zenoh_overrides(tmp_path, case, extra, where):
    (tmp_path / "d.toml").write_text(sim_text() + extra)
    with pytest.raises(ConfigError, match=where):
        load_daemon_config(tmp_path / "d.toml")
    assert cli_main(["run", "--config", str(tmp_path / "d.toml"), "--check"]) == 2


def test_allow_remote_false_refuses_zenoh_file_and_allows_it_when_set(tmp_path):
    (tmp_path / "z.json5").write_text("// a LAN listener from a hand-written file\n" + ZENOH_FILE_LAN)
    # what is checked is the effective config the daemon opens: the file first, then the daemon's
    # listen/connect lists (they replace the file's), then the overrides (a per-mode table here)
    text = sim_text(**{'zenoh_config_file = ""': 'zenoh_config_file = "z.json5"'})
    (tmp_path / "d.toml").write_text(text + '\n[telemetry.zenoh]\n"listen/endpoints" = { peer = ["tcp/0.0.0.0:7451"] }\n')
    with pytest.raises(ConfigError, match=r"telemetry\.listen\[0\] = 'tcp/0\.0\.0\.0:7451'.*z\.json5"):
        load_daemon_config(tmp_path / "d.toml")
    ok = text.replace("allow_remote = false", "allow_remote = true")
    (tmp_path / "e.toml").write_text(ok + '\n[telemetry.zenoh]\n"listen/endpoints" = { peer = ["tcp/0.0.0.0:7451"] }\n')
    load_daemon_config(tmp_path / "e.toml")


def test_bad_zenoh_file_and_key_named(tmp_path):
    (tmp_path / "z.json5").write_text("{ this is not json5 ")
    (tmp_path / "d.toml").write_text(sim_text(**{'zenoh_config_file = ""': 'zenoh_config_file = "z.json5"'}))
    with pytest.raises(ConfigError, match=r"z\.json5"):
        load_daemon_config(tmp_path / "d.toml")
    (tmp_path / "e.toml").write_text(sim_text() + '\n[telemetry.zenoh]\n"transport/link/tls/no_such_key" = 3\n')
    with pytest.raises(ConfigError, match=r'e\.toml: telemetry\.zenoh\."transport/link/tls/no_such_key" = 3'):
        load_daemon_config(tmp_path / "e.toml")


@pytest.mark.parametrize("url,refused", [
    ("udpin:0.0.0.0:14550", True), ("udp:0.0.0.0:14550", True), ("tcpin:0.0.0.0:5760", True),
    ("udpin:192.168.2.1:14550", True), ("udpbcast:192.168.2.255:14550", True),
    ("udpin:127.0.0.1:14550", False), ("tcpin:localhost:5760", False), ("udpout:192.168.2.1:14550", False),
    ("/dev/ttyACM0", False),
])
def test_allow_remote_false_refuses_listening_mavlink_urls(tmp_path, url, refused):
    text = sim_text(**{'[drivers.thrusters]\nname = "sim"\noptions = { update_rate_hz = 1000.0, latency_s = 0.0 }':
                       f'[drivers.thrusters]\nname = "mavlink"\noptions = {{ url = "{url}" }}'})
    (tmp_path / "d.toml").write_text(text)
    if refused:
        with pytest.raises(ConfigError, match=r"drivers\.thrusters\.options\.url = .*listens beyond this machine"):
            load_daemon_config(tmp_path / "d.toml")
    else:
        load_daemon_config(tmp_path / "d.toml")
    (tmp_path / "e.toml").write_text(text.replace("allow_remote = false", "allow_remote = true"))
    load_daemon_config(tmp_path / "e.toml")
