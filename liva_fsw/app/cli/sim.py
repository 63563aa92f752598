"""``liva-fsw sim``: fly the paper's scenarios on the simulated LIVA and print Tables 2-5."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from liva_fsw.app.cli.ranges import bounded
from liva_fsw.core.constants import DOF_NAMES, KINDS, SCENARIOS

CONTROLLERS = tuple(reversed(KINDS))     # the display order of the paper's tables: the hybrid first
LABEL = {"hybrid": "Hybrid", "2dof": "Two-DOF i-PID", "ipid": "i-PID", "pid": "PID"}


def register(sub) -> None:
    p = sub.add_parser("sim", help="fly the paper's scenarios (§4) in simulation and print Tables 2-5")
    p.add_argument("--scenario", default="tracking",
                   help=" | ".join(SCENARIOS) + " | all | a scenario .toml file (default: tracking)")
    p.add_argument("--controller", default="all", help=" | ".join(KINDS) + " | all (default: all)")
    p.add_argument("--seed", type=bounded("--seed", 0, 2**32 - 1, integer=True), default=None, help="random seed (default: the scenario file's)")
    p.add_argument("--duration", type=bounded("--duration", 0.0, 86400.0, lo_open=True, unit="s"), default=None, help="simulated seconds (default: the scenario's, 100)")
    p.add_argument("--gains", action="append", default=[], metavar="[KIND=]FILE",
                   help="gains file (for one controller: FILE, or KIND=FILE; repeatable)")
    p.add_argument("--vehicle", default=None, help="vehicle file (default: the shipped LIVA)")
    p.add_argument("--current-feedforward", choices=("on", "off"), default=None,
                   help="use the current observer's estimate as feed-forward (default: the gains file's)")
    p.add_argument("--plot", metavar="DIR", help="write Figures 9-12 style PNGs to DIR")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--paper", action="store_true", help="print the paper's rows beside ours")
    p.add_argument("--markdown", action="store_true", help="print Markdown tables (ours beside the paper's)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--log", metavar="FILE.mcap",
                   help="write each run as a typed flight log with the daemon's channels (several runs: "
                        "FILE-<scenario>-<controller>.mcap)")
    p.add_argument("--serve", action="store_true",
                   help="after the runs, serve them live over the Foxglove WebSocket protocol (liva-fsw live url)")
    p.add_argument("--speed", type=float, default=1.0, help="--serve: x real time (default 1)")
    p.add_argument("--live-port", type=int, default=8765, help="--serve: port (default 8765; 0: any free port)")
    p.set_defaults(func=run)


def _gains_map(specs: list[str], controllers) -> dict:
    out = {}
    for s in specs:
        if "=" in s:
            k, _, f = s.partition("=")
            out[k] = f
        elif len(controllers) == 1:
            out[controllers[0]] = s
        else:
            raise SystemExit("liva-fsw sim: with several controllers, give --gains KIND=FILE")
    return out


def paper_rows() -> dict:
    from liva_fsw.core.config import data_path, load_toml
    return load_toml(data_path("paper_tables.toml"))


def format_tables(scenario: str, results: dict, paper: dict | None = None) -> str:
    """Text tables shaped like the paper's Table 2/4 (IAE, ITAE) and Table 3/5 (ISCI, IVCI)."""
    w = 9
    head = f"{'':16s}" + "".join(f"{a:>{w}s}" for a in DOF_NAMES)
    lines = [f"== {scenario}: tracking performance (IAE | ITAE; m*s for x,y,z, rad*s for angles) =="]
    lines.append(f"{'IAE':16s}" + " " * (w * 6 - 3) + "   " + f"{'ITAE':>{w}s}")
    lines.append(head + "  |" + "".join(f"{a:>{w}s}" for a in DOF_NAMES))

    def row(name, iae, itae):
        return (f"{name:16s}" + "".join(f"{v:{w}.4g}" for v in iae) + "  |"
                + "".join(f"{v:{w}.4g}" for v in itae))

    for c, m in results.items():
        lines.append(row(LABEL.get(c, c), [m["iae"][a] for a in DOF_NAMES], [m["itae"][a] for a in DOF_NAMES]))
        if paper and c in paper:
            lines.append(row("  (paper)", paper[c]["iae"], paper[c]["itae"]))
    lines.append("")
    lines.append(f"== {scenario}: control effort (u_i = F_T,i / K_T,i) ==")
    lines.append(f"{'':16s}{'ISCI':>12s}{'IVCI':>14s}")
    for c, m in results.items():
        lines.append(f"{LABEL.get(c, c):16s}{m['isci']:12.4g}{m['ivci']:14.6g}")
        if paper and c in paper:
            lines.append(f"{'  (paper)':16s}{paper[c]['isci']:12.4g}{paper[c]['ivci']:14.6g}")
    return "\n".join(lines)


def format_markdown(scenario: str, results: dict, paper: dict) -> str:
    """Markdown version of Tables 2-5 with the paper's row under each of ours."""
    hdr = "| controller | " + " | ".join(f"IAE {a}" for a in DOF_NAMES) + " | " + " | ".join(f"ITAE {a}" for a in DOF_NAMES) + " |"
    lines = [f"#### {scenario}: IAE and ITAE (m·s, rad·s)", "", hdr, "|" + "---|" * 13]
    for c, m in results.items():
        lines.append(f"| **{LABEL.get(c, c)}** | " + " | ".join(f"{m['iae'][a]:.4g}" for a in DOF_NAMES) + " | "
                     + " | ".join(f"{m['itae'][a]:.4g}" for a in DOF_NAMES) + " |")
        if c in paper:
            lines.append("| paper | " + " | ".join(f"{v:.4g}" for v in paper[c]["iae"]) + " | "
                         + " | ".join(f"{v:.4g}" for v in paper[c]["itae"]) + " |")
    lines += ["", f"#### {scenario}: control effort", "", "| controller | ISCI | IVCI | paper ISCI | paper IVCI |",
              "|---|---|---|---|---|"]
    for c, m in results.items():
        pp = paper.get(c, {})
        lines.append(f"| {LABEL.get(c, c)} | {m['isci']:.4g} | {m['ivci']:.6g} | {pp.get('isci', '')} | {pp.get('ivci', '')} |")
    return "\n".join(lines)


def run(args) -> int:
    from liva_fsw.core.controllers import gains_scenario, load_gains
    from liva_fsw.core.metrics import tracking_error
    from liva_fsw.sim.runner import simulate
    from liva_fsw.sim.scenarios import load_scenario
    from liva_fsw.core.vehicle import load_vehicle

    scenarios = list(SCENARIOS) if args.scenario == "all" else [args.scenario]
    controllers = list(CONTROLLERS) if args.controller == "all" else [args.controller]
    for c in controllers:
        if c not in KINDS:
            print(f"liva-fsw sim: unknown controller {c!r}; one of {', '.join(KINDS)}, all", file=sys.stderr)
            return 2
    if not (0 < args.speed <= 1000):
        from liva_fsw.core.config import ConfigError
        raise ConfigError(None, "--speed", args.speed, "a factor in (0, 1000]")
    gmap = _gains_map(args.gains, controllers)
    logs: list[Path] = []
    vehicle = load_vehicle(args.vehicle)
    ff = None if args.current_feedforward is None else args.current_feedforward == "on"
    paper = paper_rows() if (args.paper or args.markdown) else {}
    out_json: dict = {}
    for sname in scenarios:
        sc = load_scenario(sname)
        res, runs = {}, {}
        for c in controllers:
            g = load_gains(c, gmap.get(c), scenario=gains_scenario(sc.name))
            r = simulate(sc, c, seed=args.seed, duration_s=args.duration, gains=g, vehicle=vehicle,
                         use_current_feedforward=ff, progress=not args.quiet and not args.json)
            if r.status != "ok":
                print(f"liva-fsw sim: {sc.name}/{c} stopped at t = {r.n * r.dt:.2f} s: {r.status}",
                      file=sys.stderr)
            res[c] = dict(r.metrics, status=r.status, wall_s=round(r.wall_s, 3),
                          simulated_s=round(r.n * r.dt, 3), seed=r.seed)
            runs[c] = r
            if args.log or args.serve:
                logs.append(_write_log(args, sc.name, c, r, vehicle, len(scenarios) * len(controllers)))
        out_json[sc.name] = res
        if args.markdown:
            print(format_markdown(sc.name, res, paper.get(sc.name, {})))
            print()
        elif not args.json:
            print(format_tables(sc.name, res, paper.get(sc.name)))
            print()
        if args.plot:
            from liva_fsw.app import plots
            d = Path(args.plot)
            d.mkdir(parents=True, exist_ok=True)
            any_r = next(iter(runs.values()))
            sl = plots.decimate(any_r.n)
            fig_a = "9" if sc.name == "tracking" else "11"
            fig_b = "10" if sc.name == "tracking" else "12"
            written = [plots.plot_paths({LABEL[c]: r.log["eta"][sl] for c, r in runs.items()},
                                        any_r.log["ref"][sl], d / f"fig{fig_a}_{sc.name}_paths.png",
                                        f"{sc.name}: path vs reference (Figure {fig_a})")]
            written.append(plots.plot_errors(any_r.t[sl], {LABEL[c]: tracking_error(r.log["eta"], r.log["ref"])[sl]
                                                            for c, r in runs.items()},
                                             d / f"fig{fig_b}_{sc.name}_errors.png",
                                             f"{sc.name}: tracking errors (Figure {fig_b} e-h)"))
            for c, r in runs.items():
                written.append(plots.plot_pwm(r.t[sl], r.log["pwm"][sl], vehicle.thruster_names,
                                              d / f"fig{fig_b}_{sc.name}_pwm_{c}.png",
                                              f"{sc.name}: {LABEL[c]} PWM per thruster (Figure {fig_b} a-d)"))
            if not (args.json or args.markdown):
                for w in written:
                    print(f"wrote {w}")
    if args.json:
        print(json.dumps(out_json, indent=2))
    if args.serve and logs:
        return _serve(logs, args)
    return 0


def _write_log(args, scenario: str, controller: str, r, vehicle, n_runs: int) -> Path:
    import tempfile

    from liva_fsw.app.log.simlog import write_sim_log
    if args.log:
        base = Path(args.log)
        path = base if n_runs == 1 else base.with_name(f"{base.stem}-{scenario}-{controller}{base.suffix or '.mcap'}")
    else:
        path = Path(tempfile.mkdtemp(prefix="liva-sim-")) / f"sim-{scenario}-{controller}.mcap"
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    write_sim_log(r, path, vehicle, scenario=scenario)
    if not args.quiet:
        print(f"wrote {path}", file=sys.stderr)
    return path


def _serve(logs: list[Path], args) -> int:
    """Replay the runs' logs one after the other on one Foxglove WebSocket server port."""
    from liva_fsw.app.live import LogReplay, app_url
    for path in logs:
        try:
            rp = LogReplay(path, port=args.live_port, speed=args.speed)
        except (OSError, RuntimeError, ValueError) as exc:
            print(f"liva-fsw sim --serve: {exc}", file=sys.stderr)
            return 1
        print(f"serving {path.name} on {rp.url} at {args.speed:g}x (web app: {app_url(rp.url)}); Ctrl-C to stop",
              file=sys.stderr, flush=True)
        try:
            rp.run()
        except KeyboardInterrupt:
            rp.stop()
            return 0
        rp.stop()
    return 0
