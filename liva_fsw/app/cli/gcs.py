"""``liva-fsw gcs``: the operator's side of the zenoh link.

    liva-fsw gcs status                      one status request, printed as JSON
    liva-fsw gcs watch [--topics state,error] [--count N]   live telemetry, one JSON line per sample
    liva-fsw gcs arm | disarm
    liva-fsw gcs start [--trajectory r1|r2|hold|waypoints] [--duration S] [--waypoints JSON]
    liva-fsw gcs abort [--action neutral|surface|hold]
    liva-fsw gcs set-gains --axis x K_P=1.2 K_D=0.4
    liva-fsw gcs keys DIR [--host NAME]...   certificates + zenoh files for the secure mode

Connects to ``--connect`` (default tcp/127.0.0.1:7447, the daemon's default listener); the vehicle
is ``--vehicle`` (default liva1).  With ``--secure DIR --role operator|observer`` it connects with
that identity's certificate (mutual TLS; a folder made by ``gcs keys``).  Exit status: 0
accepted, 1 refused (the reason is printed), 2 no reply / usage error.
"""
from __future__ import annotations

import json
import sys
import time

from liva_fsw.core.constants import TRAJECTORIES


def register(sub) -> None:
    p = sub.add_parser("gcs", help="ground station: status, telemetry watch, commands over zenoh")
    p.add_argument("--vehicle", default="liva1", help="vehicle id (daemon.vehicle_id)")
    p.add_argument("--connect", action="append", help="zenoh endpoint of the daemon (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", help="zenoh JSON5 config file (TLS, ...)")
    p.add_argument("--secure", metavar="DIR", help="a folder made by `liva-fsw gcs keys`: mutual TLS with --role's certificate")
    p.add_argument("--role", choices=("operator", "observer"), default="operator",
                   help="--secure: the identity to connect as (observer: telemetry and status only)")
    p.add_argument("--timeout", type=_positive("--timeout", 0.01, 600.0), default=5.0, help="reply timeout [s]")
    s = p.add_subparsers(dest="gcs_command", metavar="ACTION")
    s.add_parser("status", help="the daemon's status").set_defaults(func=cmd_simple, name="status")
    w = s.add_parser("watch", help="print telemetry as JSON lines")
    w.add_argument("--topics", default="**", help="comma-separated: state,reference,error,F_hat,effort,pwm,health,timing,event")
    w.add_argument("--count", type=_positive("--count", 0, 10**9, integer=True), default=0,
                   help="stop after N samples (0: until Ctrl-C)")
    w.add_argument("--seconds", type=_positive("--seconds", 0.0, 10**7), default=0.0, help="stop after S seconds (0: no limit)")
    w.add_argument("--until-gone", action="store_true", help="stop when the vehicle's liveliness token goes away")
    w.set_defaults(func=cmd_watch)
    s.add_parser("arm", help="arm (healthy sensors required)").set_defaults(func=cmd_simple, name="arm")
    s.add_parser("disarm", help="disarm: neutral thrust").set_defaults(func=cmd_simple, name="disarm")
    st = s.add_parser("start", help="start a mission")
    st.add_argument("--trajectory", choices=TRAJECTORIES)
    st.add_argument("--duration", type=_positive("--duration", 0.1, 86400.0), help="mission duration [s]")
    st.add_argument("--waypoints", help='JSON list of [x_m, y_m, z_m, yaw_deg], e.g. "[[1,0,0.5,0]]"')
    st.set_defaults(func=cmd_start)
    ab = s.add_parser("abort", help="abort the mission with an action")
    ab.add_argument("--action", choices=("neutral", "surface", "hold"))
    ab.set_defaults(func=cmd_abort)
    sg = s.add_parser("set-gains", help="set controller gains of one axis")
    sg.add_argument("--axis", required=True)
    sg.add_argument("values", nargs="+", help="KEY=VALUE (K_P, K_I, K_D, alpha, beta, a)")
    sg.set_defaults(func=cmd_set_gains)
    k = s.add_parser("keys", help="make a CA, vehicle/operator/observer certificates and the zenoh files (secure mode)")
    k.add_argument("dir", help="folder to write (must be empty or new)")
    k.add_argument("--vehicle-id", dest="key_vehicle", default="*", help="the vehicle the access rules name (default: any)")
    k.add_argument("--host", action="append", default=[], help="a name or IP address the vehicle is reached by (repeatable)")
    k.add_argument("--days", type=_positive("--days", 1, 36500, integer=True), default=3650, help="validity [days]")
    k.add_argument("--force", action="store_true", help="overwrite keys in a non-empty folder")
    k.set_defaults(func=cmd_keys)
    raw = s.add_parser("raw", help="send a raw JSON payload to a command (for testing validation)")
    raw.add_argument("command")
    raw.add_argument("payload", nargs="?", default="")
    raw.set_defaults(func=cmd_raw)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _positive(name: str, lo: float, hi: float, *, integer: bool = False):
    from liva_fsw.app.cli.ranges import bounded
    return bounded(name, lo, hi, integer=integer)


def _gs(args):
    from liva_fsw.app.telemetry import GroundStation
    cfg_file = args.zenoh_config
    if args.secure:
        from liva_fsw.app.security import SecurityError, role_config_file
        if cfg_file:
            raise SystemExit("liva-fsw gcs: give --secure or --zenoh-config, not both")
        try:
            cfg_file = str(role_config_file(args.secure, args.role))
        except SecurityError as exc:
            raise SystemExit(f"liva-fsw gcs: --secure: {exc}") from None
    return GroundStation(args.vehicle, tuple(args.connect or ["tcp/127.0.0.1:7447"]), config_file=cfg_file)


def cmd_keys(args) -> int:
    from liva_fsw.app.security import SecurityError, make_keys
    try:
        files = make_keys(args.dir, vehicle_id=args.key_vehicle, hosts=args.host, days=args.days, force=args.force)
    except SecurityError as exc:
        print(f"liva-fsw gcs keys: {exc}", file=sys.stderr)
        return 2
    for f in files:
        print(f)
    print(f"\non the vehicle, in the daemon config:\n  [telemetry]\n  secure = \"{args.dir}\"\n"
          f"  listen = [\"tls/0.0.0.0:7447\"]\n  allow_remote = true      # or tls/localhost:7447 for this machine only\n"
          f"keep ca.key off the vehicle.  on the ground:\n"
          f"  liva-fsw gcs --secure {args.dir} --role operator --connect tls/<vehicle>:7447 status", file=sys.stderr)
    return 0


def _send(args, name, payload) -> int:
    gs = _gs(args)
    try:
        ok, reply = gs.request(name, payload, timeout=args.timeout)
    finally:
        gs.close()
    print(json.dumps(reply, indent=2))
    if ok:
        return 0
    if "no reply" in str(reply.get("error", "")):
        return 2
    print(f"liva-fsw gcs {name}: refused: {reply.get('error')}", file=sys.stderr)
    return 1


def cmd_simple(args) -> int:
    return _send(args, args.name, {})


def cmd_start(args) -> int:
    req = {}
    if args.trajectory:
        req["trajectory"] = args.trajectory
    if args.duration is not None:
        req["duration_s"] = args.duration
    if args.waypoints:
        try:
            req["waypoints"] = json.loads(args.waypoints)
        except ValueError as exc:
            print(f"liva-fsw gcs start: --waypoints is not JSON: {exc}", file=sys.stderr)
            return 2
    return _send(args, "start", req)


def cmd_abort(args) -> int:
    return _send(args, "abort", {"action": args.action} if args.action else {})


def cmd_set_gains(args) -> int:
    gains = {}
    for item in args.values:
        k, sep, v = item.partition("=")
        if not sep:
            print(f"liva-fsw gcs set-gains: {item!r} is not KEY=VALUE", file=sys.stderr)
            return 2
        try:
            gains[k] = float(v)
        except ValueError:
            print(f"liva-fsw gcs set-gains: {k} = {v!r} is not a number", file=sys.stderr)
            return 2
    return _send(args, "set_gains", {"axis": args.axis, "gains": gains})


def cmd_raw(args) -> int:
    return _send(args, args.command, args.payload.encode())


def cmd_watch(args) -> int:
    import threading
    gs = _gs(args)
    n = [0]
    done = threading.Event()
    lock = threading.Lock()          # zenoh delivers on several threads: one line at a time

    def cb(topic, msg):
        with lock:
            print(json.dumps({"topic": topic, **msg}), flush=True)
            n[0] += 1
            if args.count and n[0] >= args.count:
                done.set()

    def presence(up: bool):
        with lock:
            print(json.dumps({"topic": "presence", "alive": up}), flush=True)
        if not up and args.until_gone:
            done.set()

    gs.on_presence(presence)
    gs.subscribe(cb, topics=[t.strip() for t in args.topics.split(",") if t.strip()])
    t_end = time.monotonic() + args.seconds if args.seconds else None
    try:
        while not done.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            done.wait(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        gs.close()
    return 0 if n[0] else 2
