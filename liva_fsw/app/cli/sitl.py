"""``liva-fsw sitl``: the flight daemon with its real drivers against simulated peers.

    liva-fsw sitl                                  # the 100 s tracking mission, real time
    liva-fsw sitl --duration 15 --compare          # ... beside the in-process `liva-fsw sim` run
    liva-fsw sitl --camera --scenario vehicle-tracking --trajectory r1-pool   # x, y, z from the camera
    liva-fsw sitl --peers-only                     # only the simulated vehicle and its peers
    liva-fsw sitl --board tcp:127.0.0.1:5760 --monitor tcp:127.0.0.1:5762   # a real ArduSub SITL
    liva-fsw sitl --board /dev/ttyACM0 --board-baud 115200                  # a bench autopilot

The simulated ArduSub board listens on UDP 127.0.0.1 and the simulated VN-100 serves a pty; both
are printed at start-up.  The daemon drives the board with the real ``mavlink`` thruster driver
(50 Hz RC override) and reads the pty with the real ``vn100`` driver; position comes from the
in-process ``sim`` driver, or with ``--camera`` from rendered pool-camera frames through the real
pose mapper (liva_fsw/data/daemon_sitl_camera.toml).  ``--board URL`` puts an external board in the simulated one's place
(its parameters restored when the flight ends); the plant then flies on that board's
SERVO_OUTPUT_RAW, read on ``--monitor URL`` (a second link of the board) or on the driver's own
link.  The flight is logged (``--log``) and served live like the daemon's
(``--no-live``, ``--live-port``; docs/operator.md).  See docs/daemon.md "SITL".
"""
from __future__ import annotations

import json
import sys

from liva_fsw.app.cli.ranges import bounded
from liva_fsw.core.constants import KINDS, REFERENCES, SCENARIOS, VEHICLE_SCENARIOS


def camera_line(met: dict) -> str:
    """One line on the position source and the effort: for the camera, fixes, rate, capture ->
    fix latency, frames replaced while the mapper was busy, render and solve cost."""
    pos = (met.get("drivers") or {}).get("position") or {}
    ch = met.get("chatter") or {}
    eff = (f"chatter {ch['tv_us_per_s_mean']:.0f} us/s per thruster, {100 * ch['at_limit_share_mean']:.0f} % "
           f"of the time at a rail" if ch else "chatter n/a")
    stale = f"stale-position events {met.get('stale_position_events', 0)}"
    if "fix_rate_hz" not in pos:
        return f"position: not a camera (no fix statistics); {stale}; {eff}"
    lat = pos.get("latency_s") or {}
    rate = pos.get("fix_rate_hz")
    return (f"camera {pos['resolution_px'][0]}x{pos['resolution_px'][1]} at {pos['fps']:g} fps: {pos['fixes']} fixes of "
            f"{pos['captures']} captures ({rate:.1f} Hz)" if rate else f"camera: {pos.get('fixes', 0)} fixes") + (
            f", latency median {1e3 * lat['median']:.0f} ms, p99 {1e3 * lat['p99']:.0f} ms" if lat else "") + (
            f", {pos['dropped']} replaced while the mapper was busy, render {1e3 * pos['render_cpu_mean_s']:.1f} ms CPU "
            f"({1e3 * pos['render_wall_mean_s']:.1f} ms wall), solve {1e3 * pos['solve_cpu_mean_s']:.1f} ms CPU; {stale}; {eff}")


def register(sub) -> None:
    p = sub.add_parser("sitl", help="software in the loop: the daemon's real MAVLink and VN-100 drivers "
                                    "against a simulated ArduSub board (UDP) and VN-100 (pty), or --board: an "
                                    "external board (ArduSub SITL, a bench autopilot)")
    p.add_argument("--duration", type=bounded("--duration", 0.0, 86400.0, lo_open=True, unit="s"), default=100.0, help="mission duration [s] (default 100)")
    p.add_argument("--controller", choices=KINDS, default="hybrid")
    p.add_argument("--scenario", choices=SCENARIOS + VEHICLE_SCENARIOS, default="tracking",
                   help="the simulated world's scenario (vehicle-*: its thrusters with the calibration file's dynamics)")
    p.add_argument("--seed", type=bounded("--seed", 0, 2**32 - 1, integer=True), default=1)
    p.add_argument("--trajectory", choices=REFERENCES, default=None,
                   help="fly this reference (default: the scenario's; r1-pool / r2-pool fit the pool's camera range)")
    p.add_argument("--config", help="base daemon config (default: the shipped daemon_sim.toml); its drivers "
                                    "are replaced by the SITL's")
    p.add_argument("--camera", action="store_true",
                   help="x, y, z from rendered camera frames through the real pose mapper, rendered in a process "
                        "of their own at 15 fps, 320x240 (= --config liva_fsw/data/daemon_sitl_camera.toml); with "
                        "--scenario vehicle-tracking the plant's thrusters have their dynamics")
    p.add_argument("--start-timeout", type=bounded("--start-timeout", 0.0, 3600.0, lo_open=True, unit="s"),
                   default=60.0, metavar="S",
                   help="stop when the mission has not started S s after the daemon is ready, saying what held it "
                        "(exit code 4; default 60)")
    p.add_argument("--log", help="flight log file (default: <log.dir>/<vehicle>-sitl-<time>.mcap)")
    p.add_argument("--telemetry", action="store_true", help="zenoh telemetry on the config's listen endpoints")
    p.add_argument("--no-live", action="store_true", help="no Foxglove live view (default: served as [live] says)")
    p.add_argument("--live-port", type=bounded("--live-port", 0, 65535, integer=True), metavar="PORT", help="Foxglove WebSocket port (0: any free port)")
    p.add_argument("--compare", action="store_true", help="also fly the same mission in-process (`liva-fsw sim`) "
                                                         "and print both")
    p.add_argument("--latency", action="store_true", help="also print IMU frame -> PWM at the board latency")
    p.add_argument("--peers-only", action="store_true", help="run the simulated vehicle, board and VN-100 "
                                                             "without the daemon (for your own tools), until Ctrl-C")
    p.add_argument("--board", metavar="URL", help="an external board instead of the simulated one: tcp:HOST:PORT "
                                                  "(ArduSub SITL's SERIAL0: tcp:127.0.0.1:5760), udpin:/udpout:HOST:PORT "
                                                  "or a serial device (a bench autopilot)")
    p.add_argument("--board-baud", type=bounded("--board-baud", 50, 4_000_000, integer=True), default=115200, help="baud rate of a serial --board / --monitor")
    p.add_argument("--monitor", metavar="URL", help="a second link of the --board (SITL's SERIAL1: tcp:127.0.0.1:5762) "
                                                    "whose SERVO_OUTPUT_RAW (asked at 400 Hz) feeds the plant; default: "
                                                    "the driver's own link")
    p.add_argument("--board-params-file", metavar="FILE", help="where the --board's original parameters are kept "
                                                               "(default: the driver's, under $XDG_STATE_HOME)")
    p.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def _peers_only(args) -> int:
    import time
    from liva_fsw.core.config import ConfigError
    from liva_fsw.sim.world import SimWorld
    from liva_fsw.app.sitl import Sitl
    s = Sitl(controller=args.controller, scenario=args.scenario, seed=args.seed, duration_s=args.duration,
             board_url=args.board, board_baud=args.board_baud, monitor_url=args.monitor)
    if args.board and not args.monitor:
        raise ConfigError(None, "--peers-only --board", args.board,
                          "a --monitor link too (without the daemon there is no driver link to share)")
    try:
        s.start_peers()
        w = SimWorld(s.vehicle, seed=args.seed, scenario=args.scenario, clock="realtime",
                     mission_duration_s=args.duration)
        s.world, s.actuator.world = w, w
        w.set_actuator(s.actuator)
        w.start_realtime(threaded=True)
        print(s.describe(), flush=True)
        print("[sitl] peers only (no daemon); Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        w.stop()
    finally:
        s.close()
    return 0


def run(args) -> int:
    from liva_fsw.core.config import ConfigError
    from liva_fsw.app.sitl import Sitl, inprocess_metrics

    if not (0 < args.duration <= 86400):
        raise ConfigError(None, "--duration", args.duration, "a duration in (0, 86400] s")
    if args.monitor and not args.board:
        raise ConfigError(None, "--monitor", args.monitor, "only with --board (the simulated board feeds the plant itself)")
    if args.board:
        from liva_fsw.drivers.mavlink.budget import is_serial_url
        if not (args.board.startswith(("tcp:", "tcpin:", "udp:", "udpin:", "udpout:")) or is_serial_url(args.board)):
            raise ConfigError(None, "--board", args.board, "tcp:HOST:PORT, udpin:/udpout:HOST:PORT or a serial device")
    if args.camera and args.config:
        raise ConfigError(None, "--camera", "with --config", "one of them (--camera is --config "
                          "liva_fsw/data/daemon_sitl_camera.toml)")
    if args.peers_only:
        return _peers_only(args)
    config = args.config
    if args.camera:
        from liva_fsw.core.config import data_path
        config = str(data_path("daemon_sitl_camera.toml"))
    s = Sitl(controller=args.controller, scenario=args.scenario, seed=args.seed, duration_s=args.duration,
             log_path=args.log, telemetry=args.telemetry, quiet=args.quiet, config=config,
             start_timeout_s=args.start_timeout,
             live=not args.no_live, live_port=args.live_port,
             board_url=args.board, board_baud=args.board_baud, monitor_url=args.monitor,
             board_params_file=args.board_params_file,
             trajectory=args.trajectory)
    try:
        s.start_peers()
        s.make_daemon()
        print(s.describe(), file=sys.stderr if args.json else sys.stdout, flush=True)
        code = s.fly()
        met = s.metrics()
        lat = s.latency() if args.latency else None
    finally:
        s.close()
    if met is None:
        from liva_fsw.app.sitl import EXIT_NO_MISSION
        print(f"liva-fsw sitl: no mission metrics: {s.no_mission_reason}", file=sys.stderr)
        return EXIT_NO_MISSION
    met["exit_code"] = code
    out = {"sitl": met}
    if lat is not None:
        out["latency"] = lat
    if args.compare:
        out["inprocess"] = inprocess_metrics(args.controller, args.scenario, args.seed, args.duration)
    if args.json:
        print(json.dumps(out, indent=2, default=str))
    else:
        from liva_fsw.app.cli.log import format_metrics
        from liva_fsw.core.constants import DOF_NAMES
        print(format_metrics(met))
        print(camera_line(met))
        if "inprocess" in out:
            ip = out["inprocess"]
            print("IAE     " + "".join(f"{a:>10}" for a in DOF_NAMES))
            print("sitl    " + "".join(f"{met['iae'][a]:10.4g}" for a in DOF_NAMES))
            print("sim     " + "".join(f"{ip['iae'][a]:10.4g}" for a in DOF_NAMES) + "   (in-process, ideal timing)")
        if lat is not None:
            if "imu_frame_to_board_rx" in lat:
                print("latency IMU frame -> override at the board: " + json.dumps(lat["imu_frame_to_board_rx"]))
            else:
                print("latency IMU frame -> the board's output seen by the monitor: "
                      + json.dumps(lat["imu_frame_to_board_output_seen_by_monitor"]))
    return code
