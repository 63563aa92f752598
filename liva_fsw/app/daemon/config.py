"""The flight daemon's configuration: one TOML file, validated into frozen dataclasses.

The shipped ``liva_fsw/data/daemon_sim.toml`` is the default of ``liva-fsw run --sim`` and the
documented example of every key.  Any mistake gives a :class:`~liva_fsw.core.config.ConfigError` naming
the file, the key, the bad value and what is allowed, before anything is opened.
"""
from __future__ import annotations

import ipaddress
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from liva_fsw.core.config import ConfigError, Section, data_path, did_you_mean, load_toml, summarise
from liva_fsw.core.constants import KINDS, SCENARIOS, TRAJECTORIES, VEHICLE_SCENARIOS
from liva_fsw.core.waypoints import WaypointError, parse_waypoints
from liva_fsw.app.daemon.failsafe import ACTIONS, HAZARDS, FailsafeConfig

CLOCKS = ("realtime", "fast")

DEFAULT_SIM_CONFIG = "daemon_sim.toml"


@dataclass(frozen=True)
class DriverSpec:
    name: str
    options: dict


@dataclass(frozen=True)
class MissionConfig:
    trajectory: str = "r1"
    duration_s: float = 100.0
    timeout_margin_s: float = 10.0
    # waypoints: rows of x, y, z [m] and yaw [rad] (the file gives yaw in degrees)
    waypoints: np.ndarray | None = None
    max_speed_m_s: float = 0.25
    max_yaw_rate_rad_s: float = math.radians(15.0)
    dwell_s: float = 2.0
    cold_start: bool = True
    accept_radius_m: float = 0.2
    # the pool box waypoints must stay in (from a pool map file), with this margin to the walls,
    # the floor and the surface [m]; None: no pool known
    pool: tuple | None = None            # ((x0, x1), (y0, y1), surface_z, floor_z), metres
    pool_file: str | None = None
    wall_margin_m: float = 0.3


@dataclass(frozen=True)
class TelemetryConfig:
    enabled: bool = True
    rate_hz: float = 20.0
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    allow_remote: bool = False
    multicast_scouting: bool = False
    zenoh_config_file: str | None = None
    zenoh: dict = field(default_factory=dict)     # extra "key" = json5-value overrides (TLS, ACL)
    secure: str | None = None                      # a `liva-fsw gcs keys` folder: mutual TLS + access control
    commands: "CommandLimits" = None               # type: ignore[assignment]

    def __post_init__(self):
        if self.commands is None:
            object.__setattr__(self, "commands", CommandLimits())


@dataclass(frozen=True)
class CommandLimits:
    """What the daemon accepts from zenoh before a command reaches the loop."""
    max_bytes: int = 65536           # a command payload larger than this is refused unread
    rate_hz: float = 20.0            # actuating commands (all but status): sustained rate ...
    burst: int = 40                  # ... and burst (a token bucket)
    status_rate_hz: float = 100.0    # status requests (observers poll it)
    queue: int = 64                  # validated requests waiting for the loop
    max_waypoints: int = 1000


@dataclass(frozen=True)
class LogConfig:
    """``[log]``: the typed MCAP flight log (liva_fsw/app/log/, docs/operator.md)."""
    enabled: bool = True
    dir: str = "flightlogs"
    flush_interval_s: float = 0.5
    fsync: bool = True
    rotate_mb: float = 256.0          # a new part file after this many MB (0: never)
    rotate_s: float = 0.0             # ... or after this many seconds (0: never)
    keep_mb: float = 0.0              # delete the oldest logs of log.dir beyond this total (0: never)
    recover_on_start: bool = True     # rewrite cut-short logs of log.dir with their index at start-up
    state_rate_hz: float = 100.0      # /liva/state (control ticks go at the control rate)
    tf_rate_hz: float = 50.0          # /tf
    image_rate_hz: float = 1.0        # /liva/camera/image and annotations (0: no images)
    image_scale: float = 0.5
    jpeg_quality: int = 70


@dataclass(frozen=True)
class LiveConfig:
    """``[live]``: the Foxglove WebSocket server (liva_fsw/app/live.py, docs/operator.md)."""
    enabled: bool = True
    host: str = "127.0.0.1"           # beyond loopback only with telemetry.allow_remote = true
    port: int = 8765                  # 0: any free port (printed at start-up)
    state_rate_hz: float = 50.0
    tf_rate_hz: float = 30.0
    image_rate_hz: float = 5.0
    image_scale: float = 1.0
    jpeg_quality: int = 80


@dataclass(frozen=True)
class SimConfig:
    scenario: str = "tracking"
    seed: int = 1
    clock: str = "fast"
    physics_dt_s: float = 0.001
    auto_arm: bool = False         # --sim on a fresh machine arms and starts by itself
    auto_start_after_s: float = 0.5
    exit_when_done: bool = False
    place_at_start: bool = True


@dataclass(frozen=True)
class DaemonConfig:
    file: str
    vehicle_id: str
    control_rate_hz: float
    esc_rate_hz: float
    controller: str
    gains_file: str | None
    vehicle_file: str | None
    gc_freeze: bool
    status_interval_s: float
    hold_after_mission: bool
    attitude: DriverSpec
    position: DriverSpec
    thrusters: DriverSpec
    mission: MissionConfig
    failsafes: dict[str, FailsafeConfig]
    telemetry: TelemetryConfig
    log: LogConfig
    sim: SimConfig | None
    neutral_confirm_timeout_s: float = 2.0
    gil_switch_interval_s: float = 0.0002
    gil_gate_us: float = 150.0           # other threads stand aside this long before a deadline (0: off; gate.py)
    rt_priority: int = 0                 # SCHED_FIFO priority of the control thread (0: normal scheduling)
    cpu_affinity: tuple[int, ...] = ()   # CPUs of the control thread (empty: any)
    spin_us: float = 100.0               # busy-wait before each deadline (docs/daemon.md, "Timing")
    # PM QoS CPU latency request held while a real-time clock flies (clock.CpuLatencyRequest):
    # no CPU idle state deeper than this [us]; -1: leave the machine's setting alone
    cpu_latency_us: int = 0
    gains_in_mission: bool = False          # set_gains refused while a mission flies unless true
    gain_change_ratio: float = 2.0          # set_gains: each gain within this factor of the flying set
    # F_hat's model of the thrust (liva_fsw.core.thrust_response): "auto" = the calibration's
    # dynamics when the backend's thrusters have them (real ones do), "calibration", "none"
    thrust_model: str = "auto"
    thrust_model_latency_s: float = 0.004   # send -> board output (ArduSub's measured median)
    live: LiveConfig = field(default_factory=LiveConfig)

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz

    def with_(self, **kw) -> "DaemonConfig":
        return replace(self, **kw)


def _cpus(d) -> tuple[int, ...]:
    """[daemon] cpu_affinity: CPU numbers for the control thread ([] or absent: any CPU)."""
    if not d.has("cpu_affinity"):
        return ()
    v = d.raw("cpu_affinity")
    if not isinstance(v, list) or not all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c < 4096 for c in v):
        d.fail("cpu_affinity", v, "a list of CPU numbers (integers >= 0), e.g. [1]")
    return tuple(v)


# (threshold key, default threshold, default window, default action, threshold upper bound)
_FAILSAFE_DEFAULTS = {
    "stale_imu": ("threshold_s", 0.1, 0.0, "surface", 2.0),
    "stale_position": ("threshold_s", 0.5, 0.0, "hold", 10.0),
    "thruster_link": ("threshold_s", None, 0.2, "neutral", None),
    "non_finite": ("threshold_s", None, 0.0, "neutral", None),
    "tracking_error": ("threshold_m", 2.0, 1.0, "hold", 50.0),
    "depth_limit": ("threshold_m", 20.0, 0.0, "surface", 500.0),
    "mission_timeout": ("threshold_s", None, 0.0, "hold", None),
    "loop_stall": ("threshold_s", 0.5, 0.0, "warn", 5.0),
    "hold_error": ("threshold_m", 1.0, 5.0, "surface", 50.0),
}


def _is_loopback_host(host: str) -> bool:
    host = host.strip()
    if host.startswith("[") and "]" in host:
        host = host[1:].split("]")[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _is_loopback_endpoint(ep: str) -> bool:
    """True for endpoints that only reach this machine: 127.0.0.0/8, ::1, localhost, unix sockets."""
    proto, _, rest = ep.partition("/")
    if proto.startswith("unixsock"):
        return True
    host = rest.split("#")[0]
    if host.startswith("["):
        host = host[1:].split("]")[0]
    else:
        host = host.rsplit(":", 1)[0]
    return _is_loopback_host(host)


# MAVLink connection strings (pymavlink's mavutil syntax) that listen for peers: udpin:HOST:PORT,
# udp:HOST:PORT (mavutil's udp: listens), tcpin:HOST:PORT; udpbcast: broadcasts to the LAN.
_MAV_LISTEN = re.compile(r"^(udpin|udp|tcpin|udpbcast):(\[[^\]]*\]|[^:]*):\d+$")


def listening_urls(value, where: str = ""):
    """Every (where, url, host) in a driver's options (nested tables and arrays included) that is
    a MAVLink URL listening on (or broadcasting to) a network: what ``allow_remote = false``
    refuses unless the host is loopback."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from listening_urls(v, f"{where}.{k}" if where else str(k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from listening_urls(v, f"{where}[{i}]")
    elif isinstance(value, str):
        m = _MAV_LISTEN.match(value.strip())
        if m:
            yield where, value, m.group(2)


def _driver(sec: Section, role: str) -> DriverSpec:
    d = sec.sub(role)
    name = d.string("name")
    from liva_fsw.core import registry
    known = registry.available(role)
    if name not in known:
        raise ConfigError(sec.file, f"drivers.{role}.name", name,
                          "one of " + (", ".join(sorted(known)) or "(no drivers registered)") + did_you_mean(name, known))
    opts = d.raw("options", {})
    if not isinstance(opts, dict):
        raise ConfigError(sec.file, f"drivers.{role}.options", opts, "a table")
    # the options are the driver's to validate (its Section rejects unknown ones); errors name this file
    opts = dict(opts)
    opts.setdefault("config_file", str(sec.file))
    return DriverSpec(name, opts)


def load_pool_box(path: str | Path):
    """The pool box of a pool map file: ((x0, x1), (y0, y1), surface_z, floor_z) [m]."""
    from liva_fsw.drivers.pool_map import load_pool_box as _box
    b = _box(path)
    return (b.x_range, b.y_range, b.surface_z, b.floor_z)


def _mission(m: Section, depth_limit_m: float, default_pool: str | None) -> MissionConfig:
    traj = m.string("trajectory", "r1", choices=TRAJECTORIES)
    margin = m.number("wall_margin_m", 0.3, lo=0.0, hi=5.0)
    pool_file = m.string("pool_map", "")
    if pool_file:
        p = Path(pool_file)
        if not p.is_absolute():
            p = Path(m.file).parent / p
        pool_file = str(p)
    else:
        pool_file = default_pool
    pool = load_pool_box(pool_file) if pool_file else None
    wps = None
    if traj == "waypoints" or m.has("waypoints"):
        raw = m.raw("waypoints")
        try:
            wps = parse_waypoints(raw)
        except WaypointError as exc:
            raise ConfigError(m.file, m._key("waypoints") + exc.where, exc.value, exc.allowed) from None
        from liva_fsw.app.daemon.mission import check_route
        bad = check_route(wps, pool, depth_limit_m, margin)
        if bad is not None:
            where, value, allowed = bad
            raise ConfigError(m.file, m._key("waypoints") + where, value, allowed)
    return MissionConfig(
        trajectory=traj,
        duration_s=m.number("duration_s", 100.0, lo=0.0, lo_open=True, hi=86400.0),
        timeout_margin_s=m.number("timeout_margin_s", 10.0, lo=0.0, hi=3600.0),
        waypoints=wps,
        max_speed_m_s=m.number("max_speed_m_s", 0.25, lo=0.0, lo_open=True, hi=3.0),
        max_yaw_rate_rad_s=math.radians(m.number("max_yaw_rate_deg_s", 15.0, lo=0.0, lo_open=True, hi=180.0)),
        dwell_s=m.number("dwell_s", 2.0, lo=0.0, hi=600.0),
        cold_start=m.boolean("cold_start", True),
        accept_radius_m=m.number("accept_radius_m", 0.2, lo=0.0, lo_open=True, hi=100.0),
        pool=pool, pool_file=pool_file, wall_margin_m=margin,
    )


def _failsafes(f: Section) -> dict[str, FailsafeConfig]:
    for k in f.table:
        if k not in HAZARDS:
            raise ConfigError(f.file, f"failsafe.{k}", f.table[k],
                              "a failsafe among " + ", ".join(HAZARDS) + did_you_mean(k, HAZARDS))
    out = {}
    for name, (unit, thr_default, win_default, act_default, thr_hi) in _FAILSAFE_DEFAULTS.items():
        s = f.sub(name, {})
        thr = math.inf
        if thr_default is not None:
            thr = s.number(unit, thr_default, lo=0.0, lo_open=True, hi=thr_hi)
        thr2 = math.inf
        if name in ("tracking_error", "hold_error"):
            thr2 = math.radians(s.number("threshold_att_deg", 45.0, lo=0.0, lo_open=True, hi=180.0))
        out[name] = FailsafeConfig(
            name=name,
            enabled=s.boolean("enabled", True),
            threshold=thr,
            window_s=s.number("window_s", win_default, lo=0.0, hi=600.0),
            action=s.string("action", act_default, choices=ACTIONS),
            threshold2=thr2,
        )
    return out


def _zenoh_effective(t: Section, tcfg: TelemetryConfig):
    """Build the zenoh config the daemon will open (file, then endpoints, then overrides), as
    the daemon does: a bad JSON5 file or a bad override key is a ConfigError naming it.  Returns
    the config (for the loopback check)."""
    from liva_fsw.app.telemetry import ZenohConfigError, zenoh_config
    try:
        return zenoh_config(tcfg.listen, tcfg.connect, multicast_scouting=tcfg.multicast_scouting,
                            config_file=tcfg.zenoh_config_file, overrides=tcfg.zenoh)
    except ZenohConfigError as exc:
        if exc.key is None:
            raise ConfigError(tcfg.zenoh_config_file, "<zenoh JSON5>", summarise(exc.detail),
                              "a zenoh JSON5 config file zenoh accepts") from None
        raise ConfigError(t.file, t._key(f"zenoh.\"{exc.key}\""), exc.value, f"a value zenoh accepts ({exc.detail})") from None


def _endpoint_list(v) -> list[str]:
    """zenoh's listen/connect endpoints: a list, or a table per mode (router/peer/client)."""
    if isinstance(v, list):
        return [str(e) for e in v]
    if isinstance(v, dict):
        out = []
        for x in v.values():
            out += _endpoint_list(x)
        return out
    return []


def _check_local_only(t: Section, tcfg: TelemetryConfig, zcfg) -> None:
    """``allow_remote = false``: nothing in the effective zenoh config may reach beyond this
    machine -- listen or connect endpoints (from the daemon config, the JSON5 file or the
    overrides), multicast scouting or gossip to the LAN."""
    import json as _json
    where = (f"{t.file}: telemetry.zenoh / " if tcfg.zenoh else "") + (tcfg.zenoh_config_file or "")
    for key in ("listen/endpoints", "connect/endpoints"):
        try:
            eps = _endpoint_list(_json.loads(zcfg.get_json(key)))
        except Exception:
            eps = []
        for i, ep in enumerate(eps):
            if not _is_loopback_endpoint(ep):
                raise ConfigError(t.file, f"telemetry.{key.split('/')[0]}[{i}]", ep,
                                  "a loopback or unix-socket endpoint: allow_remote = false (the endpoint comes from "
                                  + (where.strip(' /:') or "the daemon config") + "); set telemetry.allow_remote = true "
                                  "to reach beyond this machine, with telemetry.secure (mutual TLS)")
    try:
        mc = _json.loads(zcfg.get_json("scouting/multicast/enabled"))
    except Exception:
        mc = False
    if mc:
        raise ConfigError(t.file, "telemetry.multicast_scouting", True,
                          "false while allow_remote = false (multicast scouting announces the daemon to the LAN)")


def _telemetry(t: Section, root_file) -> TelemetryConfig:
    def endpoints(key, default):
        raw = t.raw(key, default)
        if not isinstance(raw, list) or not all(isinstance(e, str) and "/" in e for e in raw):
            raise ConfigError(t.file, t._key(key), raw, "an array of zenoh endpoints like \"tcp/127.0.0.1:7447\"")
        return tuple(raw)

    listen = endpoints("listen", ["tcp/127.0.0.1:7447"])
    connect = endpoints("connect", [])
    allow_remote = t.boolean("allow_remote", False)

    def file_key(key, allowed):
        v = t.raw(key, "")
        if not isinstance(v, str):
            raise ConfigError(t.file, t._key(key), v, "a path (string)")
        if not v:
            return None
        p = Path(v)
        if not p.is_absolute():
            p = Path(t.file).parent / p
        return p

    zpath = file_key("zenoh_config_file", "")
    if zpath is not None and not zpath.is_file():
        raise ConfigError(t.file, t._key("zenoh_config_file"), str(zpath), "an existing zenoh JSON5 config file")
    secure = file_key("secure", "")
    if secure is not None:
        from liva_fsw.app.security import SecurityError, vehicle_config_file
        try:
            sfile = vehicle_config_file(secure)
        except SecurityError as exc:
            raise ConfigError(t.file, t._key("secure"), str(secure), str(exc)) from None
        if zpath is not None:
            raise ConfigError(t.file, t._key("zenoh_config_file"), str(zpath),
                              "empty when telemetry.secure is set (the secure folder has the daemon's zenoh file)")
        zpath = sfile
        for key, eps in (("listen", listen), ("connect", connect)):
            for i, ep in enumerate(eps):
                if not ep.startswith(("tls/", "quic/")):
                    raise ConfigError(t.file, f"{t._key(key)}[{i}]", ep,
                                      "a tls/ endpoint when telemetry.secure is set (a plain endpoint would "
                                      "let anyone in without a certificate), e.g. \"tls/localhost:7447\"")
    extra = t.raw("zenoh", {})
    if not isinstance(extra, dict):
        raise ConfigError(t.file, t._key("zenoh"), extra, "a table of zenoh config keys")
    c = t.sub("commands", {})
    limits = CommandLimits(
        max_bytes=c.integer("max_bytes", 65536, lo=64, hi=1 << 20),
        rate_hz=c.number("rate_hz", 20.0, lo=0.1, hi=1000.0),
        burst=c.integer("burst", 40, lo=1, hi=10000),
        status_rate_hz=c.number("status_rate_hz", 100.0, lo=0.1, hi=10000.0),
        queue=c.integer("queue", 64, lo=1, hi=4096),
    )
    tcfg = TelemetryConfig(
        enabled=t.boolean("enabled", True),
        rate_hz=t.number("rate_hz", 20.0, lo=0.0, lo_open=True, hi=1000.0),
        listen=listen, connect=connect, allow_remote=allow_remote,
        multicast_scouting=t.boolean("multicast_scouting", False),
        zenoh_config_file=str(zpath) if zpath is not None else None,
        zenoh=dict(extra),
        secure=str(secure) if secure is not None else None,
        commands=limits,
    )
    if tcfg.enabled:
        zcfg = _zenoh_effective(t, tcfg)
        if not allow_remote:
            _check_local_only(t, tcfg, zcfg)
    return tcfg


def _check_drivers_local(path, drivers: dict[str, DriverSpec]) -> None:
    for role, spec in drivers.items():
        for where, url, host in listening_urls({k: v for k, v in spec.options.items() if k != "config_file"}):
            if not _is_loopback_host(host):
                raise ConfigError(path, f"drivers.{role}.options.{where}", url,
                                  "a serial device or a loopback URL (e.g. udpin:127.0.0.1:14550): this URL listens "
                                  "beyond this machine, and telemetry.allow_remote = false")


def load_daemon_config(path: str | Path | None = None, *, sim_default: bool = False) -> DaemonConfig:
    """Load and validate a daemon config file (the shipped sim config when ``path`` is None).
    Every key is read through :class:`~liva_fsw.core.config.Section`; a key no one reads is an
    error with a "did you mean"."""
    if path is None:
        path = data_path(DEFAULT_SIM_CONFIG)
    path = Path(path)
    doc = load_toml(path)
    root = Section(doc, path)
    for k in doc:
        if k not in _SECTIONS:
            raise ConfigError(path, k, summarise(doc[k]), "a section among " + ", ".join(_SECTIONS) + did_you_mean(k, _SECTIONS))
    d = root.sub("daemon")
    vid = d.string("vehicle_id")
    if not vid or len(vid) > 64 or not all(c.isalnum() or c in "-_" for c in vid):
        raise ConfigError(path, "daemon.vehicle_id", vid, "1-64 letters, digits, '-' and '_' (it is a zenoh key chunk)")
    rate = d.number("control_rate_hz", 1000.0, lo=1.0, hi=2000.0)
    esc = d.number("esc_rate_hz", 50.0, lo=1.0, hi=2000.0)
    if esc > rate:
        raise ConfigError(path, "daemon.esc_rate_hz", esc, f"at most the control rate ({rate:g} Hz)")

    def opt_path(key):
        v = d.raw(key, "")
        if not isinstance(v, str):
            raise ConfigError(path, f"daemon.{key}", v, "a path (string)")
        if not v:
            return None
        p = Path(v)
        if not p.is_absolute():
            p = path.parent / p
        if not p.is_file():
            raise ConfigError(path, f"daemon.{key}", v, "an existing file")
        return str(p)

    drivers_sec = root.sub("drivers")
    drivers = {role: _driver(drivers_sec, role) for role in ("attitude", "position", "thrusters")}
    sim = None
    if "sim" in doc:
        s = root.sub("sim")
        sim = SimConfig(
            scenario=s.string("scenario", "tracking", choices=SCENARIOS + VEHICLE_SCENARIOS),
            seed=s.integer("seed", 1, lo=0, hi=2**32 - 1),
            clock=s.string("clock", "fast", choices=CLOCKS),
            physics_dt_s=s.number("physics_dt_s", 0.001, lo=1e-5, hi=0.01),
            auto_arm=s.boolean("auto_arm", False),
            auto_start_after_s=s.number("auto_start_after_s", 0.5, lo=0.0, hi=600.0),
            exit_when_done=s.boolean("exit_when_done", False),
            place_at_start=s.boolean("place_at_start", True),
        )
    lg = root.sub("log", {})
    failsafes = _failsafes(root.sub("failsafe", {}))
    # the pool box for waypoint checks: mission.pool_map, else the camera's map, else (simulated
    # backend) the shipped pool map the simulated camera sees
    pos_opts = drivers["position"].options
    default_pool = None
    if isinstance(pos_opts.get("map_file"), str) and pos_opts["map_file"]:
        mp = Path(pos_opts["map_file"])
        default_pool = str(mp if mp.is_absolute() else path.parent / mp)
    elif sim is not None:
        default_pool = str(data_path("pool_map.toml"))
    depth = failsafes["depth_limit"].threshold if failsafes["depth_limit"].enabled else math.inf
    telemetry = _telemetry(root.sub("telemetry", {}), path)
    cfg = DaemonConfig(
        file=str(path),
        vehicle_id=vid,
        control_rate_hz=rate,
        esc_rate_hz=esc,
        controller=d.string("controller", "hybrid", choices=KINDS),
        gains_file=opt_path("gains"),
        vehicle_file=opt_path("vehicle"),
        gc_freeze=d.boolean("gc_freeze", True),
        status_interval_s=d.number("status_interval_s", 1.0, lo=0.05, hi=60.0),
        hold_after_mission=d.boolean("hold_after_mission", True),
        neutral_confirm_timeout_s=d.number("neutral_confirm_timeout_s", 2.0, lo=0.05, hi=30.0),
        gil_switch_interval_s=d.number("gil_switch_interval_s", 0.0002, lo=1e-5, hi=0.1),
        gil_gate_us=d.number("gil_gate_us", 150.0, lo=0.0, hi=500.0),
        rt_priority=d.integer("rt_priority", 0, lo=0, hi=99),
        cpu_affinity=_cpus(d),
        spin_us=d.number("spin_us", 100.0, lo=0.0, hi=1000.0),
        cpu_latency_us=d.integer("cpu_latency_us", 0, lo=-1, hi=100000),
        gains_in_mission=d.boolean("gains_in_mission", False),
        gain_change_ratio=d.number("gain_change_ratio", 2.0, lo=1.0, hi=100.0),
        thrust_model=d.string("thrust_model", "auto", choices=("auto", "calibration", "none")),
        thrust_model_latency_s=d.number("thrust_model_latency_s", 0.004, lo=0.0, hi=1.0),
        attitude=drivers["attitude"],
        position=drivers["position"],
        thrusters=drivers["thrusters"],
        mission=_mission(root.sub("mission", {}), depth, default_pool),
        failsafes=failsafes,
        telemetry=telemetry,
        log=_log(lg),
        sim=sim,
    )
    cfg = cfg.with_(live=_live(root.sub("live", {}), telemetry))
    root.finish()
    if not telemetry.allow_remote:
        _check_drivers_local(path, drivers)
    return cfg


_SECTIONS = ("daemon", "drivers", "mission", "failsafe", "telemetry", "log", "live", "sim")


def _log(lg: Section) -> LogConfig:
    """The ``[log]`` section (flight log: files, rotation, rates)."""
    return LogConfig(
        enabled=lg.boolean("enabled", True),
        dir=lg.string("dir", "flightlogs"),
        flush_interval_s=lg.number("flush_interval_s", 0.5, lo=0.01, hi=1.0),
        fsync=lg.boolean("fsync", True),
        rotate_mb=lg.number("rotate_mb", 256.0, lo=0.0, hi=1e6),
        rotate_s=lg.number("rotate_s", 0.0, lo=0.0, hi=86400.0),
        keep_mb=lg.number("keep_mb", 0.0, lo=0.0, hi=1e9),
        recover_on_start=lg.boolean("recover_on_start", True),
        state_rate_hz=lg.number("state_rate_hz", 100.0, lo=0.0, hi=2000.0),
        tf_rate_hz=lg.number("tf_rate_hz", 50.0, lo=0.0, hi=2000.0),
        image_rate_hz=lg.number("image_rate_hz", 1.0, lo=0.0, hi=60.0),
        image_scale=lg.number("image_scale", 0.5, lo=0.05, hi=1.0),
        jpeg_quality=lg.integer("jpeg_quality", 70, lo=10, hi=100),
    )


def _live(lv: Section, tel: TelemetryConfig) -> LiveConfig:
    """The ``[live]`` section (Foxglove WebSocket server); a host beyond loopback needs remote
    access enabled (``telemetry.allow_remote``), as zenoh's endpoints do."""
    host = lv.string("host", "127.0.0.1")
    if not tel.allow_remote and not _is_loopback_host(host):
        raise ConfigError(lv.file, lv._key("host"), host,
                          "a loopback address (127.0.0.1, ::1, localhost); set telemetry.allow_remote = true "
                          "to serve the live view beyond this machine")
    return LiveConfig(
        enabled=lv.boolean("enabled", True),
        host=host,
        port=lv.integer("port", 8765, lo=0, hi=65535),
        state_rate_hz=lv.number("state_rate_hz", 50.0, lo=0.0, hi=2000.0),
        tf_rate_hz=lv.number("tf_rate_hz", 30.0, lo=0.0, hi=2000.0),
        image_rate_hz=lv.number("image_rate_hz", 5.0, lo=0.0, hi=60.0),
        image_scale=lv.number("image_scale", 1.0, lo=0.05, hi=1.0),
        jpeg_quality=lv.integer("jpeg_quality", 80, lo=10, hi=100),
    )
