"""Configuration hardening (issue 11, "Configuration"): one case per finding.

Every loader reads through :class:`liva_fsw.core.config.Section`, which records the keys it read;
a key no one read is an error with a "did you mean" (the old loaders ignored it: ``control_rate
= 200.0`` flew at 1000 Hz).  Numbers have upper bounds (``stale_imu.threshold_s = 100`` was
accepted).  Files that cannot be read give one line, not a traceback.  ``--check`` builds the
drivers and opens the devices, the zenoh session and the log folder (it said OK for configs that
failed at run time).  Numeric command-line options are range-checked (``liva-fsw sim --duration
-5`` printed ``ValueError: negative dimensions are not allowed``).
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from liva_fsw.app.cli import main as cli_main
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.core.config import ConfigError, data_path, load_toml

SIM = data_path("daemon_sim.toml").read_text()


def write(tmp_path, text: str, name: str = "d.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def replaced(text: str, a: str, b: str) -> str:
    assert a in text, a
    return text.replace(a, b, 1)


def vehicle_text(**drivers) -> str:
    """The shipped sim config turned into a vehicle config (no [sim]) with real drivers."""
    s = SIM
    s = s[:s.index("\n[sim]\n")] + "\n" + s[s.index("# Failsafes"):]
    opts = {"attitude": 'name = "vn100"\noptions = { port = "/dev/null", baud = 115200 }',
            "position": 'name = "camera"\noptions = { source = { kind = "v4l2", device = "/dev/null" } }',
            "thrusters": 'name = "mavlink"\noptions = { url = "/dev/null" }'}
    opts.update(drivers)
    for role in ("attitude", "position", "thrusters"):
        old = f'[drivers.{role}]\nname = "sim"\noptions = {{ {"update_rate_hz" if role == "thrusters" else "rate_hz"} = 1000.0, latency_s = 0.0 }}'
        s = replaced(s, old, f"[drivers.{role}]\n" + opts[role])
    return s


def check(path, capsys) -> tuple[int, str]:
    code = cli_main(["run", "--config", str(path), "--check"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


# ---- unknown keys, did you mean ---------------------------------------------------------------

@pytest.mark.parametrize("a,b,key,hint", [
    ("control_rate_hz = 1000.0", "control_rate = 200.0", "daemon.control_rate", "control_rate_hz"),
    ("duration_s = 100.0", "duraton_s = 100.0", "mission.duraton_s", "duration_s"),
    ("threshold_s = 0.1\n", "treshold_s = 0.1\n", "failsafe.stale_imu.treshold_s", "threshold_s"),
    ("rate_hz = 20.0 ", "rate_hzz = 20.0 ", "telemetry.rate_hzz", "rate_hz"),
    ("fsync = true", "fsynk = true", "log.fsynk", "fsync"),
    ("physics_dt_s = 0.001", "physics_dt = 0.001", "sim.physics_dt", "physics_dt_s"),
    ("[failsafe.stale_imu]", "[failsafe.stale_imus]", "failsafe.stale_imus", "stale_imu"),
    ("[telemetry]", "[telemetri]", "telemetri", "telemetry"),
])
def test_daemon_config_unknown_keys(tmp_path, a, b, key, hint):
    p = write(tmp_path, replaced(SIM, a, b))
    with pytest.raises(ConfigError) as ei:
        load_daemon_config(p)
    msg = str(ei.value)
    assert f": {key} = " in msg and f"did you mean '{hint}'" in msg, msg


def test_driver_options_unknown_key(tmp_path, capsys):
    p = write(tmp_path, replaced(SIM, "options = { rate_hz = 1000.0, latency_s = 0.0 }",
                                 "options = { rate_hx = 1000.0, latency_s = 0.0 }"))
    code, err = check(p, capsys)
    assert code == 2 and f"{p}: drivers.attitude.options.rate_hx = 1000.0: an unknown key (did you mean 'rate_hz'?)" in err


def test_driver_options_vn100_unknown_key():
    from liva_fsw.core.ports import DriverOptionError
    from liva_fsw.drivers.vn100 import Vn100
    with pytest.raises(DriverOptionError, match=r"drivers\.attitude\.options\.bauds = 115200: an unknown key \(did you mean 'baud'\?\)"):
        Vn100({"port": "/dev/null", "bauds": 115200})


@pytest.mark.parametrize("loader,file,a,b,key,hint", [
    ("vehicle", "vehicle.toml", "mass_kg", "mass_kgs", "rigid_body.mass_kgs", "mass_kg"),
    ("gains", "gains/tracking/hybrid.toml", "K_I = 0.0686522", "K_i = 0.0686522", "axis.x.K_i", "K_I"),
    ("thrusters", "thrusters.toml", "deadband_us", "dead_band_us", "table[0].dead_band_us", "deadband_us"),
    ("scenario", "scenarios/tracking.toml", "speed_mean_m_s", "speed_mean", "current.speed_mean", "speed_mean_m_s"),
    ("camera", "camera.toml", "fx_px", "fxpx", "camera.fxpx", "fx_px"),
    ("pool map", "pool_map.toml", "rpy_deg = [180.0, 0.0, 0.0]", "rpy_dg = [180.0, 0.0, 0.0]", "marker[0].rpy_dg", "rpy_deg"),
])
def test_data_files_unknown_keys(tmp_path, loader, file, a, b, key, hint):
    src = data_path(*file.split("/"))
    text = replaced(src.read_text(), a, b)
    p = tmp_path / src.name
    p.write_text(text)
    if loader == "thrusters":
        from liva_fsw.core.thruster import load_thruster_model
        from liva_fsw.core.vehicle import load_vehicle
        call = lambda: load_thruster_model(p, load_vehicle().thruster_names)  # noqa: E731
    elif loader == "vehicle":
        (tmp_path / "thrusters.toml").write_text(data_path("thrusters.toml").read_text())
        from liva_fsw.core.vehicle import load_vehicle
        call = lambda: load_vehicle(p)  # noqa: E731
    elif loader == "gains":
        from liva_fsw.core.controllers import load_gains
        call = lambda: load_gains("hybrid", p)  # noqa: E731
    elif loader == "scenario":
        from liva_fsw.sim.scenarios import load_scenario
        call = lambda: load_scenario(p)  # noqa: E731
    elif loader == "camera":
        from liva_fsw.drivers.camera_model import load_camera
        call = lambda: load_camera(p)  # noqa: E731
    else:
        from liva_fsw.drivers.pool_map import load_map
        call = lambda: load_map(p)  # noqa: E731
    with pytest.raises(ConfigError) as ei:
        call()
    msg = str(ei.value)
    # an optional key misspelt: "an unknown key (did you mean ...)"; a required one: "required
    # (is '<misspelt>' a misspelling of it?)" -- either way both names are in the message
    bad = key.rsplit(".", 1)[-1]
    assert str(p) in msg, msg
    assert (f"{key} = " in msg and f"did you mean '{hint}'" in msg) or \
        (f"{key[:-len(bad)]}{hint} = <missing>: this key is required (is '{bad}' a misspelling of it?)" in msg), msg


# ---- bounds ----------------------------------------------------------------------------------

@pytest.mark.parametrize("a,b,key", [
    ("threshold_s = 0.1\n", "threshold_s = 100\n", r"failsafe\.stale_imu\.threshold_s = 100\.0: a number in \(0, 2\] s"),
    ("threshold_m = 20.0 ", "threshold_m = 20000.0 ", r"failsafe\.depth_limit\.threshold_m = 20000\.0: a number in \(0, 500\] m"),
    ("threshold_s = 0.5\n", "threshold_s = 60\n", r"failsafe\.stale_position\.threshold_s = 60\.0: a number in \(0, 10\] s"),
])
def test_upper_bounds_with_units(tmp_path, a, b, key):
    with pytest.raises(ConfigError, match=key):
        load_daemon_config(write(tmp_path, replaced(SIM, a, b)))


# ---- files that cannot be read: one line -------------------------------------------------------

def test_non_utf8_toml(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_bytes(b'[daemon]\nvehicle_id = "\xff\xfe"\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: <encoding> = 'byte 0xff at line 2': UTF-8 text"):
        load_toml(p)
    code, err = check(p, capsys)
    assert code == 2 and err.count("\n") == 1


def test_directory_as_config(tmp_path, capsys):
    code, err = check(tmp_path, capsys)
    assert code == 2 and "a file, not a directory" in err and err.count("\n") == 1


def test_unreadable_config(tmp_path, capsys, monkeypatch):
    p = write(tmp_path, SIM)
    if os.geteuid() != 0:
        p.chmod(0)
    else:                                   # root reads anything: the OS answer, injected
        real = Path.read_bytes

        def deny(self):
            if self == p:
                raise PermissionError(13, "Permission denied", str(self))
            return real(self)
        monkeypatch.setattr(Path, "read_bytes", deny)
    code, err = check(p, capsys)
    assert code == 2 and "permission denied" in err and err.count("\n") == 1


def test_bad_sim_driver_options_one_line(tmp_path, capsys):
    p = write(tmp_path, replaced(SIM, "options = { rate_hz = 1000.0, latency_s = 0.0 }",
                                 'options = { rate_hz = "fast", latency_s = 0.0 }'))
    code, err = check(p, capsys)
    assert code == 2 and f"{p}: drivers.attitude.options.rate_hz = 'fast': a number" in err


def test_bad_vn100_baud_one_line(tmp_path, capsys):
    p = write(tmp_path, vehicle_text(attitude='name = "vn100"\noptions = { port = "/dev/null", baud = 12345 }'))
    code, err = check(p, capsys)
    assert code == 2 and "drivers.attitude.options.baud = 12345: one of 9600" in err and err.count("\n") == 1


# ---- --check opens what a start opens ----------------------------------------------------------

def test_check_missing_serial_port(tmp_path, capsys):
    p = write(tmp_path, vehicle_text(attitude='name = "vn100"\noptions = { port = "/dev/ttyNOPE9", baud = 115200 }'))
    code, err = check(p, capsys)
    assert code == 2 and "drivers.attitude.options.port = '/dev/ttyNOPE9': a device that exists" in err


def test_check_opens_a_real_device(tmp_path, capsys):
    p = write(tmp_path, vehicle_text())      # /dev/null: a character device anyone may open
    code = cli_main(["run", "--config", str(p), "--check", "--no-telemetry", "--no-log"])
    out = capsys.readouterr().out
    assert code == 0 and "devices /dev/null" in out


def test_check_bad_zenoh_json5(tmp_path, capsys):
    (tmp_path / "z.json5").write_text("{ listen: [")
    p = write(tmp_path, replaced(SIM, 'zenoh_config_file = ""', 'zenoh_config_file = "z.json5"'))
    code, err = check(p, capsys)
    assert code == 2 and "z.json5" in err and "<zenoh JSON5>" in err


def test_check_zenoh_port_in_use(tmp_path, capsys):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        p = write(tmp_path, replaced(SIM, 'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]'))
        code, err = check(p, capsys)
    finally:
        s.close()
    assert code == 2 and f"telemetry.listen = ['tcp/127.0.0.1:{port}']: endpoints zenoh can open" in err


def test_check_log_dir_is_a_file(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    p = write(tmp_path, replaced(SIM, 'dir = "flightlogs"', f'dir = "{tmp_path / "afile"}"'))
    code, err = check(p, capsys)
    assert code == 2 and "log.dir" in err and "a folder (it is a file)" in err


def test_check_ok_lists_what_it_opened(tmp_path, capsys):
    p = write(tmp_path, replaced(SIM, 'listen = ["tcp/127.0.0.1:7447"]', f'listen = ["unixsock-stream/{tmp_path}/z.sock"]'))
    code = cli_main(["run", "--config", str(p), "--check"])
    out = capsys.readouterr().out
    assert code == 0 and "drivers sim/sim/sim" in out and "zenoh unixsock-stream" in out and "log folder" in out


# ---- numeric command-line options --------------------------------------------------------------

@pytest.mark.subprocess
def test_sim_negative_duration_is_a_usage_error():
    r = subprocess.run([sys.executable, "-m", "liva_fsw", "sim", "--duration", "-5"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "argument --duration: -5 is outside the allowed range: a number in (0, 86400] s" in r.stderr


@pytest.mark.parametrize("argv,what", [
    (["run", "--sim", "--check", "--seed", "-1"], "argument --seed"),
    (["run", "--sim", "--check", "--rate", "0"], "argument --rate"),
    (["run", "--sim", "--check", "--duration", "nan"], "argument --duration"),
    (["calib", "pool-map", "grid", "--spacing-m", "-1", "--out", "x.toml"], "argument --spacing-m"),
    (["calib", "thrusters", "sweep", "--max-current-a", "0"], "argument --max-current-a"),
    (["gcs", "--timeout", "-1", "status"], "argument --timeout"),
    (["calib", "thrusters", "step", "--hold-s", "-1"], "argument --hold-s"),
    (["calib", "thrusters", "step", "--tare-samples", "0"], "argument --tare-samples"),
    (["calib", "thrusters", "step", "--instrument-delay-s", "nan"], "argument --instrument-delay-s"),
    (["run", "--sim", "--check", "--live-port", "70000"], "argument --live-port"),
    (["sitl", "--live-port", "-1"], "argument --live-port"),
])
def test_numeric_options_range_checked(argv, what, capsys):
    with pytest.raises(SystemExit) as ei:
        cli_main(argv)
    assert ei.value.code == 2 and what in capsys.readouterr().err
