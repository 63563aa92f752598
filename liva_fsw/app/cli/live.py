"""``liva-fsw live``: the operator's view in Foxglove.

    liva-fsw live url [--config FILE]           the daemon's Foxglove WebSocket URL (and the app link)
    liva-fsw live layout [--out FILE]           the shipped Foxglove layout (path, or a copy)
    liva-fsw live replay FLIGHT.mcap [--speed]  serve a flight log's channels as if live

The daemon serves its channels itself (``[live]`` in its config, 127.0.0.1:8765 by default); see
docs/operator.md.
"""
from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser("live", help="the live view in Foxglove: URL, layout, replay of a log")
    s = p.add_subparsers(dest="live_command", metavar="ACTION")
    u = s.add_parser("url", help="print the daemon's Foxglove WebSocket URL")
    u.add_argument("--config", help="daemon config (default: the shipped daemon_sim.toml)")
    u.set_defaults(func=cmd_url)
    lay = s.add_parser("layout", help="print the path of the shipped Foxglove layout (or copy it)")
    lay.add_argument("--out", help="copy the layout to this file")
    lay.set_defaults(func=cmd_layout)
    r = s.add_parser("replay", help="serve a flight log over the Foxglove WebSocket protocol")
    r.add_argument("file")
    r.add_argument("--speed", type=float, default=1.0, help="x real time (default 1)")
    r.add_argument("--port", type=int, default=8765)
    r.add_argument("--host", default="127.0.0.1", help="bind address (loopback unless you mean it)")
    r.add_argument("--loop", action="store_true", help="start again at the end")
    r.set_defaults(func=cmd_replay)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def cmd_url(args) -> int:
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.app.live import app_url, layout_path, ws_url
    cfg = load_daemon_config(args.config)
    lv = cfg.live
    if not lv.enabled:
        print(f"{cfg.file}: the live view is off ([live] enabled = false)", file=sys.stderr)
        return 1
    url = ws_url(lv.host, lv.port)
    print(url)
    print(f"  Foxglove: Open connection -> Foxglove WebSocket -> {url}", file=sys.stderr)
    print(f"  or the web app: {app_url(url)}", file=sys.stderr)
    print(f"  layout: Layouts -> Import from file -> {layout_path()}", file=sys.stderr)
    if lv.port == 0:
        print("  (port 0: the daemon picks a free port and prints it at start-up: 'live view ws://...')",
              file=sys.stderr)
    return 0


def cmd_layout(args) -> int:
    from liva_fsw.app.live import layout_path
    src = layout_path()
    if args.out:
        import shutil
        shutil.copyfile(src, args.out)
        print(args.out)
    else:
        print(src)
    return 0


def cmd_replay(args) -> int:
    from liva_fsw.core.config import ConfigError
    from liva_fsw.app.daemon.config import _is_loopback_host
    from liva_fsw.app.live import LogReplay, app_url
    if not (0 < args.speed <= 1000):
        raise ConfigError(None, "--speed", args.speed, "a factor in (0, 1000]")
    if not _is_loopback_host(args.host):
        print(f"liva-fsw live replay: serving on {args.host}, beyond this machine", file=sys.stderr)
    try:
        rp = LogReplay(args.file, host=args.host, port=args.port, speed=args.speed, loop=args.loop)
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"liva-fsw live replay: {exc}", file=sys.stderr)
        return 1
    print(rp.url, flush=True)
    print(f"  {len(rp.messages)} messages on {len(rp.channels)} channels at {args.speed:g}x; "
          f"web app: {app_url(rp.url)}; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        rp.run()
    except KeyboardInterrupt:
        pass
    finally:
        rp.stop()
    return 0
