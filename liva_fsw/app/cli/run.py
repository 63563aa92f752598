"""``liva-fsw run``: the flight daemon.

    liva-fsw run --config /etc/liva/daemon.toml        # on the vehicle (systemd runs this)
    liva-fsw run --sim                                 # the paper's 4.1 tracking mission, simulated
    liva-fsw run --sim --controller pid --scenario worst-case --duration 30 --realtime

With ``--sim`` the daemon uses ``liva_fsw/data/daemon_sim.toml`` (or ``--config``), arms and starts
the mission by itself unless ``--wait-for-gcs``, and prints the flight's metrics when the mission
ends (accumulated as it flies: with or without a log, whatever the mission's length).
"""
from __future__ import annotations

import dataclasses
import json
import sys

from liva_fsw.app.cli.ranges import bounded
from liva_fsw.core.constants import KINDS, SCENARIOS, TRAJECTORIES, VEHICLE_SCENARIOS


def register(sub) -> None:
    p = sub.add_parser("run", help="run the flight daemon (on the vehicle, or --sim on the simulated backend)")
    p.add_argument("--config", help="daemon config file (TOML); default with --sim: the shipped daemon_sim.toml")
    p.add_argument("--sim", action="store_true", help="simulated backend (default config daemon_sim.toml)")
    p.add_argument("--controller", choices=KINDS, help="override daemon.controller")
    p.add_argument("--scenario", choices=SCENARIOS + VEHICLE_SCENARIOS, help="override sim.scenario")
    p.add_argument("--seed", type=bounded("--seed", 0, 2**32 - 1, integer=True), help="override sim.seed")
    p.add_argument("--duration", type=bounded("--duration", 0.0, 86400.0, lo_open=True, unit="s"), help="mission duration [s] (override mission.duration_s)")
    p.add_argument("--trajectory", choices=TRAJECTORIES, help="override mission.trajectory")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--realtime", action="store_true", help="simulated clock at wall-clock rate")
    g.add_argument("--fast", action="store_true", help="simulated clock as fast as the CPU allows (default for --sim)")
    p.add_argument("--rate", type=bounded("--rate", 1.0, 2000.0, unit="Hz"), help="override daemon.control_rate_hz")
    p.add_argument("--esc-rate", type=bounded("--esc-rate", 1.0, 2000.0, unit="Hz"), help="override daemon.esc_rate_hz")
    p.add_argument("--log", help="flight log file (default: <log.dir>/<vehicle>-<time>.mcap)")
    p.add_argument("--no-log", action="store_true", help="write no flight log")
    p.add_argument("--listen", action="append", help="zenoh listen endpoint (repeatable; overrides telemetry.listen)")
    p.add_argument("--no-telemetry", action="store_true", help="no zenoh session")
    p.add_argument("--no-live", action="store_true", help="no Foxglove live view (overrides live.enabled)")
    p.add_argument("--live-port", type=bounded("--live-port", 0, 65535, integer=True), metavar="PORT",
                   help="Foxglove WebSocket port (overrides live.port; 0: any free port)")
    p.add_argument("--vehicle-id", help="override daemon.vehicle_id")
    p.add_argument("--wait-for-gcs", action="store_true", help="--sim: do not arm/start by itself; wait for commands")
    p.add_argument("--stay", action="store_true", help="--sim: keep running after the mission (until SIGTERM)")
    p.add_argument("--json", action="store_true", help="print the final metrics as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--check", action="store_true",
                   help="validate the config, build the drivers, open and close every device, the zenoh session "
                        "and the log folder, and exit")
    p.set_defaults(func=run)


def build_config(args):
    from liva_fsw.core.config import ConfigError
    from liva_fsw.app.daemon.config import load_daemon_config

    cfg = load_daemon_config(args.config) if args.config else (load_daemon_config(None) if args.sim else None)
    if cfg is None:
        raise ConfigError(None, "--config", None, "give --config FILE (or --sim for the simulated backend)")
    kw = {}
    if args.controller:
        kw["controller"] = args.controller
    if args.rate:
        kw["control_rate_hz"] = float(args.rate)
    if args.esc_rate:
        kw["esc_rate_hz"] = float(args.esc_rate)
    if args.vehicle_id:
        kw["vehicle_id"] = args.vehicle_id
    esc = kw.get("esc_rate_hz", cfg.esc_rate_hz)
    rate = kw.get("control_rate_hz", cfg.control_rate_hz)
    if not (1.0 <= rate <= 2000.0) or not (1.0 <= esc <= rate):
        raise ConfigError(None, "--rate/--esc-rate", (rate, esc), "1 <= esc rate <= control rate <= 2000 Hz")
    m = cfg.mission
    if args.duration is not None:
        if not (0 < args.duration <= 86400):
            raise ConfigError(None, "--duration", args.duration, "a duration in (0, 86400] s")
        m = dataclasses.replace(m, duration_s=float(args.duration))
    if args.trajectory:
        m = dataclasses.replace(m, trajectory=args.trajectory)
    kw["mission"] = m
    t = cfg.telemetry
    if args.no_telemetry:
        t = dataclasses.replace(t, enabled=False)
    if args.listen:
        from liva_fsw.app.daemon.config import _is_loopback_endpoint
        if not t.allow_remote:
            for ep in args.listen:
                if not _is_loopback_endpoint(ep):
                    raise ConfigError(None, "--listen", ep, "a loopback or unix-socket endpoint (allow_remote is off)")
        t = dataclasses.replace(t, listen=tuple(args.listen))
    kw["telemetry"] = t
    if args.no_log:
        kw["log"] = dataclasses.replace(cfg.log, enabled=False)
    if args.no_live or args.live_port is not None:
        if args.live_port is not None and not (0 <= args.live_port <= 65535):
            raise ConfigError(None, "--live-port", args.live_port, "a TCP port in [0, 65535]")
        kw["live"] = dataclasses.replace(cfg.live, enabled=cfg.live.enabled and not args.no_live,
                                         port=cfg.live.port if args.live_port is None else int(args.live_port))
    if cfg.sim is not None:
        s = cfg.sim
        if args.scenario:
            s = dataclasses.replace(s, scenario=args.scenario)
            if not args.trajectory:          # each scenario flies its paper reference (4.1: r1, 4.2: r2)
                from liva_fsw.sim.scenarios import load_scenario
                kw["mission"] = dataclasses.replace(kw["mission"], trajectory=load_scenario(args.scenario).reference)
        if args.seed is not None:
            s = dataclasses.replace(s, seed=int(args.seed))
        if args.realtime:
            s = dataclasses.replace(s, clock="realtime")
        if args.fast:
            s = dataclasses.replace(s, clock="fast")
        if args.wait_for_gcs:
            s = dataclasses.replace(s, auto_arm=False)
        if args.stay:
            s = dataclasses.replace(s, exit_when_done=False)
        kw["sim"] = s
    elif args.sim or args.scenario or args.realtime or args.fast:
        raise ConfigError(cfg.file, "sim", None, "a [sim] section (this config drives real hardware)")
    return cfg.with_(**kw)


def run_check(cfg, args) -> int:
    """``--check``: liva_fsw/app/check.py opens and closes what a start would."""
    from liva_fsw.app.check import check_all
    backend = _backend(cfg)
    done = check_all(cfg, backend, log_path=None if args.no_log else args.log)
    print(f"{cfg.file}: OK (vehicle {cfg.vehicle_id}, {cfg.control_rate_hz:g} Hz loop, ESC {cfg.esc_rate_hz:g} Hz, "
          f"drivers {cfg.attitude.name}/{cfg.position.name}/{cfg.thrusters.name}, controller {cfg.controller}; "
          f"checked: {'; '.join(done)})")
    return 0


def _backend(cfg):
    if cfg.sim is not None:         # a [sim] section: the simulated vehicle
        from liva_fsw.sim.backend import SimBackend
        return SimBackend(cfg)
    from liva_fsw.core.ports import Backend
    return Backend()                # the vehicle


def run(args) -> int:
    from liva_fsw.app.daemon import Daemon, run_daemon

    cfg = build_config(args)
    from liva_fsw.app.daemon.clock import check_clock
    check_clock(cfg)                # a fast simulated clock with a real device: refused, before anything opens
    if args.check:
        return run_check(cfg, args)
    backend = None                  # the vehicle (liva_fsw.core.ports.Backend)
    if cfg.sim is not None:         # a [sim] section: the simulated vehicle
        from liva_fsw.sim.backend import SimBackend
        backend = SimBackend(cfg)
    d = Daemon(cfg, backend=backend, log_path=args.log, quiet=args.quiet)
    code = run_daemon(d)
    met = daemon_metrics(d)
    met["exit_code"] = code
    if args.json:
        print(json.dumps(met, indent=2))
    elif met.get("iae") is not None:
        from liva_fsw.app.cli.log import format_metrics
        print(format_metrics(met))
    elif d.exit_code == 0 and not args.quiet:
        print(f"no mission flown ({d.stop_reason})", file=sys.stderr)
    return code


def daemon_metrics(d) -> dict:
    """What the daemon knows when it stops: the first mission's metrics (accumulated in flight, so
    nothing is read back from the log), the exit, loop timing and the log's state."""
    cfg = d.cfg
    bm = d.backend.metadata()
    out = {"file": str(d.log_path) if d.log_path and cfg.log.enabled else None, "controller": cfg.controller,
           "scenario": bm.get("scenario", ""), "seed": str(bm.get("seed", "")), "clock": d.clock.kind,
           "rate_hz": cfg.control_rate_hz, "missions": len(d.metrics_list)}
    if d.metrics_list:
        m = d.metrics_list[0].result()
        out.update(mission_s=m["mission_s"], error_source=m["error_source"], truncated=False,
                   metrics_source="accumulated in flight" + ("" if m["final"] else " (mission still running at exit)"),
                   iae=m["iae"], itae=m["itae"], isci=m["isci"], ivci=m["ivci"], mission_complete=m["complete"])
    else:
        out.update(iae=None)
    from liva_fsw.app.daemon.snapshot import log_health
    out.update(stop_reason=d.stop_reason, neutral_confirmed=d.neutral_confirmed, timing=d.stats.summary(),
               log=log_health(d) if d.log is None else {"state": "open"}, live=d.live_url)
    if d.final_log_health is not None:
        out["log"] = d.final_log_health
    return out
