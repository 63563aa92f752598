"""``liva-fsw run --check``: everything a start would open, opened and closed, without flying.

The config file is already validated when this runs (every key, every bound).  Here the rest of
what a start needs is tried, each step a function of its own, each failure a
:class:`~liva_fsw.core.config.ConfigError` naming the key and the file:

* the vehicle, gains and thruster calibration files load;
* every driver is built from its options (unknown or bad options are errors, as at a start);
* every device path in the drivers' options (``/dev/...``: serial ports, cameras) opens and
  closes (exists, is a device, this user may open it);
* the zenoh session opens with the effective config (the JSON5 file, the endpoints, the
  overrides): a port in use, a bad certificate path or a bad file is found now;
* the log folder exists (or can be made) and takes a file.

Each returns a line saying what it checked, for the ``OK`` report.
"""
from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from liva_fsw.core.config import ConfigError


def check_files(cfg) -> str:
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.core.vehicle import load_vehicle
    v = load_vehicle(cfg.vehicle_file)
    load_gains(cfg.controller, cfg.gains_file)
    return f"vehicle {v.path.name}, gains {Path(cfg.gains_file).name if cfg.gains_file else cfg.controller + ' (shipped)'}"


def check_drivers(cfg, backend) -> str:
    """Build (never open) each driver the daemon would fly, through the backend it would fly."""
    from liva_fsw.core.vehicle import load_vehicle
    backend.setup(load_vehicle(cfg.vehicle_file), mission_duration_s=cfg.mission.duration_s)
    made = []
    try:
        for role in ("attitude", "position", "thrusters"):
            spec = getattr(cfg, role)
            made.append(backend.make_driver(role, spec.name, spec.options))
    finally:
        for drv in made:
            try:
                drv.close()
            except Exception:
                pass
        try:
            backend.close()
        except Exception:
            pass
    return "drivers " + "/".join(getattr(cfg, r).name for r in ("attitude", "position", "thrusters"))


def device_paths(value, where: str = ""):
    """(where, path) for every string option naming a device (``/dev/...``)."""
    if isinstance(value, dict):
        for k, v in value.items():
            if k != "config_file":
                yield from device_paths(v, f"{where}.{k}" if where else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from device_paths(v, f"{where}[{i}]")
    elif isinstance(value, str) and value.startswith("/dev/"):
        yield where, value


def check_devices(cfg) -> str:
    opened = []
    for role in ("attitude", "position", "thrusters"):
        spec = getattr(cfg, role)
        for where, path in device_paths(spec.options):
            key = f"drivers.{role}.options.{where}"
            try:
                st = os.stat(path)
            except FileNotFoundError:
                raise ConfigError(cfg.file, key, path, "a device that exists (is it plugged in? a udev rule's name?)") from None
            except OSError as exc:
                raise ConfigError(cfg.file, key, path, f"a device this user can reach ({exc.strerror})") from None
            if not stat.S_ISCHR(st.st_mode):
                raise ConfigError(cfg.file, key, path, "a character device (a serial port or a camera)")
            try:
                fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            except PermissionError:
                raise ConfigError(cfg.file, key, path, "a device this user may open (permission denied: the "
                                                       "dialout / video group?)") from None
            except OSError as exc:
                raise ConfigError(cfg.file, key, path, f"a device that opens ({exc.strerror})") from None
            os.close(fd)
            opened.append(path)
    return "devices " + (", ".join(opened) if opened else "(none named)")


def check_zenoh(cfg) -> str:
    """Open (and close) the daemon's zenoh session with its effective config."""
    t = cfg.telemetry
    if not t.enabled:
        return "telemetry off"
    import zenoh
    from liva_fsw.app.telemetry import RX_MAX_MESSAGE_BYTES, ZenohConfigError, zenoh_config
    try:
        zc = zenoh_config(t.listen, t.connect, multicast_scouting=t.multicast_scouting,
                          config_file=t.zenoh_config_file, overrides=t.zenoh,
                          rx_max_message_bytes=max(RX_MAX_MESSAGE_BYTES, 4 * t.commands.max_bytes))
    except ZenohConfigError as exc:
        raise ConfigError(cfg.file, "telemetry.zenoh", exc.key or t.zenoh_config_file, exc.detail) from None
    try:
        session = zenoh.open(zc)
    except Exception as exc:
        what = str(exc).strip().splitlines()
        raise ConfigError(cfg.file, "telemetry.listen", list(t.listen),
                          "endpoints zenoh can open (" + (what[0] if what else type(exc).__name__)
                          + (f"; zenoh file {t.zenoh_config_file}" if t.zenoh_config_file else "") + ")") from None
    session.close()
    return "zenoh " + ", ".join(t.listen) + (f" ({Path(t.zenoh_config_file).name})" if t.zenoh_config_file else "")


def check_log_dir(cfg, log_path: str | None = None) -> str:
    lg = cfg.log
    if not lg.enabled:
        return "log off"
    d = Path(log_path).parent if log_path else Path(lg.dir)
    key = "--log" if log_path else "log.dir"
    if d.exists() and not d.is_dir():
        raise ConfigError(cfg.file, key, str(d), "a folder (it is a file)")
    if not d.exists():                 # a start makes it: its nearest existing parent must take it
        parent = next((p for p in d.absolute().parents if p.exists()), Path("/"))
        if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
            raise ConfigError(cfg.file, key, str(d), f"a folder this user can make (in {parent}: not writable)")
        return f"log folder {d} (made at start)"
    try:
        fd, name = tempfile.mkstemp(prefix=".liva-check-", dir=d)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise ConfigError(cfg.file, key, str(d), f"a folder this user can write ({exc.strerror or exc})") from None
    return f"log folder {d}"


def check_all(cfg, backend, *, log_path: str | None = None) -> list[str]:
    """Every check, in the order a start meets them; the report lines."""
    return [check_files(cfg), check_drivers(cfg, backend), check_devices(cfg), check_log_dir(cfg, log_path),
            check_zenoh(cfg)]
