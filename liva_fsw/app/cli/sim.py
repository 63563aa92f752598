"""``liva-fsw sim``: fly the paper's scenarios on the simulated LIVA and print Tables 2-5.

One seed (the scenario file's, or ``--seed``) prints the paper's tables for that run; ``--seeds
1-20`` flies every seed (on a Dask cluster: embedded, or ``--scheduler``) and prints the seed
median and worst of IAE, ITAE, ISCI, IVCI and the PWM chatter figure beside the paper's row.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from liva_fsw.app.cli.ranges import bounded
from liva_fsw.core.constants import DOF_NAMES, KINDS, REFERENCES, SCENARIOS, VEHICLE_SCENARIOS

CONTROLLERS = tuple(reversed(KINDS))     # the display order of the paper's tables: the hybrid first
LABEL = {"hybrid": "Hybrid", "2dof": "Two-DOF i-PID", "ipid": "i-PID", "pid": "PID"}
#: The seeds results are reported on unless told otherwise; the tuner's default seeds are disjoint.
REPORT_SEEDS = "1-20"


def register(sub) -> None:
    p = sub.add_parser("sim", help="fly the paper's scenarios (§4) in simulation and print Tables 2-5")
    p.add_argument("--scenario", default="tracking",
                   help=" | ".join(SCENARIOS + VEHICLE_SCENARIOS) + " | paper (the first two) | vehicle (the last two: "
                        "the realistic path) | all | a scenario .toml file (default: tracking)")
    p.add_argument("--controller", default="all", help=" | ".join(KINDS) + " | all (default: all)")
    p.add_argument("--seed", type=bounded("--seed", 0, 2**32 - 1, integer=True), default=None, help="random seed (default: the scenario file's)")
    p.add_argument("--seeds", metavar="LIST", default=None,
                   help=f"fly every seed of LIST (e.g. {REPORT_SEEDS}, 1-5,9) and print the seed median and worst")
    p.add_argument("--trajectory", choices=REFERENCES, default=None,
                   help="fly this reference instead of the scenario's (e.g. r1-pool, r2-pool: sized to the pool)")
    p.add_argument("--duration", type=bounded("--duration", 0.0, 86400.0, lo_open=True, unit="s"), default=None, help="simulated seconds (default: the scenario's, 100)")
    p.add_argument("--gains", action="append", default=[], metavar="[KIND=]FILE",
                   help="gains file (for one controller: FILE, or KIND=FILE; repeatable)")
    p.add_argument("--gain-scale", type=bounded("--gain-scale", 0.0, 100.0, lo_open=True), default=None, metavar="S",
                   help="multiply every axis' K_P, K_I and K_D by S (the effort a softer loop saves: "
                        "docs/results.md, \"The effort floor\")")
    p.add_argument("--thrust-model", choices=("on", "off"), default=None,
                   help="F_hat's model of the thrusters' dynamics in the scenarios whose thrusters lag "
                        "(default: on; off: F_hat takes the command for the thrust, the paper's assumption)")
    p.add_argument("--vehicle", default=None, help="vehicle file (default: the shipped LIVA)")
    p.add_argument("--current-feedforward", choices=("on", "off"), default=None,
                   help="use the current observer's estimate as feed-forward (default: the gains file's)")
    p.add_argument("--plot", metavar="DIR", help="write Figures 9-12 style PNGs to DIR (one seed)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--paper", action="store_true", help="print the paper's rows beside ours")
    p.add_argument("--markdown", action="store_true", help="print Markdown tables (ours beside the paper's)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="with --seeds: run on this Dask scheduler (tcp://host:8786 or a scheduler file)")
    p.add_argument("--workers", type=bounded("--workers", 1, 256, integer=True), default=None,
                   help="with --seeds: worker processes of the embedded cluster (default: 2 or the cores)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--log", metavar="FILE.mcap",
                   help="write each run as a typed flight log with the daemon's channels (several runs: "
                        "FILE-<scenario>-<controller>.mcap)")
    p.add_argument("--serve", action="store_true",
                   help="after the runs, serve them live over the Foxglove WebSocket protocol (liva-fsw live url)")
    p.add_argument("--speed", type=float, default=1.0, help="--serve: x real time (default 1)")
    p.add_argument("--live-port", type=int, default=8765, help="--serve: port (default 8765; 0: any free port)")
    p.set_defaults(func=run)


def scale_gains(g, s: float | None):
    """``g`` with every axis' K_P, K_I, K_D multiplied by ``s`` (None: as it is)."""
    if s is not None and s != 1.0:
        from liva_fsw.core.constants import DOF_NAMES
        for ax in DOF_NAMES:
            g.set(ax, K_P=g.get(ax, "K_P") * s, K_I=g.get(ax, "K_I") * s, K_D=g.get(ax, "K_D") * s)
    return g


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
    """The paper's Tables 2-5 by scenario; a vehicle scenario (``vehicle-<paper scenario>``) is
    set beside the paper's rows of the scenario it flies through the realistic path."""
    from liva_fsw.core.config import data_path, load_toml
    rows = load_toml(data_path("paper_tables.toml"))
    for v in VEHICLE_SCENARIOS:
        base = v.removeprefix("vehicle-")
        if base in rows:
            rows[v] = rows[base]
    return rows


SCENARIO_SETS = {"all": SCENARIOS + VEHICLE_SCENARIOS, "paper": SCENARIOS, "vehicle": VEHICLE_SCENARIOS}


def _chatter_cells(m: dict) -> tuple[str, str, str]:
    c = m.get("chatter")
    if not c:
        return "-", "-", "-"
    return f"{c['tv_us_per_s_mean']:.4g}", f"{c['tv_us_per_s_max']:.4g}", f"{100 * c['at_limit_share_max']:.3g}"


def format_tables(scenario: str, results: dict, paper: dict | None = None) -> str:
    """Text tables shaped like the paper's Table 2/4 (IAE, ITAE) and Table 3/5 (ISCI, IVCI), with
    the PWM chatter figure beside the effort."""
    w = 9
    head = f"{'':16s}" + "".join(f"{a:>{w}s}" for a in DOF_NAMES)
    lines = [f"== {scenario}: tracking performance (IAE | ITAE; m*s for x,y,z, rad*s for angles) =="]
    lines.append(f"{'IAE':16s}" + " " * (w * 6 - 3) + "   " + f"{'ITAE':>{w}s}")
    lines.append(head + "  |" + "".join(f"{a:>{w}s}" for a in DOF_NAMES))

    def row(name, iae, itae):
        return (f"{name:16s}" + "".join(f"{v:{w}.4g}" for v in iae) + "  |"
                + "".join(f"{v:{w}.4g}" for v in itae))

    for c, m in results.items():
        if "iae" not in m:
            lines.append(f"{LABEL.get(c, c):16s}  ({m.get('status')})")
            continue
        lines.append(row(LABEL.get(c, c), [m["iae"][a] for a in DOF_NAMES], [m["itae"][a] for a in DOF_NAMES]))
        if paper and c in paper:
            lines.append(row("  (paper)", paper[c]["iae"], paper[c]["itae"]))
    lines.append("")
    lines.append(f"== {scenario}: control effort (u_i = F_T,i / K_T,i) and PWM chatter ==")
    lines.append(f"{'':16s}{'ISCI':>12s}{'IVCI':>14s}{'TV us/s mean':>15s}{'TV max':>10s}{'at limit %':>12s}")
    for c, m in results.items():
        if "isci" not in m:
            continue
        tv, tvm, lim = _chatter_cells(m)
        lines.append(f"{LABEL.get(c, c):16s}{m['isci']:12.4g}{m['ivci']:14.6g}{tv:>15s}{tvm:>10s}{lim:>12s}")
        if paper and c in paper:
            lines.append(f"{'  (paper)':16s}{paper[c]['isci']:12.4g}{paper[c]['ivci']:14.6g}")
    lines.append("TV: total variation of the PWM on the wire per second (mean over the thrusters, largest); "
                 "at limit: largest share of time a thruster's PWM sat at a rail")
    return "\n".join(lines)


def format_markdown(scenario: str, results: dict, paper: dict) -> str:
    """Markdown version of Tables 2-5 with the paper's row under each of ours."""
    hdr = "| controller | " + " | ".join(f"IAE {a}" for a in DOF_NAMES) + " | " + " | ".join(f"ITAE {a}" for a in DOF_NAMES) + " |"
    lines = [f"#### {scenario}: IAE and ITAE (m·s, rad·s)", "", hdr, "|" + "---|" * 13]
    for c, m in results.items():
        if "iae" not in m:
            continue
        lines.append(f"| **{LABEL.get(c, c)}** | " + " | ".join(f"{m['iae'][a]:.4g}" for a in DOF_NAMES) + " | "
                     + " | ".join(f"{m['itae'][a]:.4g}" for a in DOF_NAMES) + " |")
        if c in paper:
            lines.append("| paper | " + " | ".join(f"{v:.4g}" for v in paper[c]["iae"]) + " | "
                         + " | ".join(f"{v:.4g}" for v in paper[c]["itae"]) + " |")
    lines += ["", f"#### {scenario}: control effort and PWM chatter", "",
              "| controller | ISCI | IVCI | paper ISCI | paper IVCI | PWM TV µs/s (mean) | PWM TV µs/s (max) | at limit % (max) |",
              "|---|---|---|---|---|---|---|---|"]
    for c, m in results.items():
        if "isci" not in m:
            continue
        pp = paper.get(c, {})
        tv, tvm, lim = _chatter_cells(m)
        lines.append(f"| {LABEL.get(c, c)} | {m['isci']:.4g} | {m['ivci']:.6g} | {pp.get('isci', '')} | "
                     f"{pp.get('ivci', '')} | {tv} | {tvm} | {lim} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# many seeds

def _flat(m: dict) -> dict:
    """The figures of one run as name -> number (iae_x, ..., isci, ivci, tv_mean, ...)."""
    out = {}
    for a in DOF_NAMES:
        out[f"iae_{a}"] = m["iae"][a]
        out[f"itae_{a}"] = m["itae"][a]
    out["isci"], out["ivci"] = m["isci"], m["ivci"]
    c = m.get("chatter") or {}
    out["tv_us_per_s_mean"] = c.get("tv_us_per_s_mean", float("nan"))
    out["tv_us_per_s_max"] = c.get("tv_us_per_s_max", float("nan"))
    out["at_limit_share_max"] = c.get("at_limit_share_max", float("nan"))
    return out


def summarise(runs: list[dict]) -> dict:
    """Seed median and worst (largest) of every figure over the runs that completed; runs that
    stopped early (diverged, non-finite, error) are counted in ``failed`` and named."""
    ok = [r for r in runs if r.get("status") == "ok" and "iae" in r]
    failed = [{"seed": r.get("seed"), "status": r.get("status")} for r in runs if r not in ok]
    out = {"seeds": [r.get("seed") for r in runs], "n_ok": len(ok), "failed": failed}
    if ok:
        flat = [_flat(r) for r in ok]
        keys = flat[0].keys()
        out["median"] = {k: float(np.median([f[k] for f in flat])) for k in keys}
        out["worst"] = {k: float(np.max([f[k] for f in flat])) for k in keys}
        out["worst_seed"] = {k: ok[int(np.argmax([f[k] for f in flat]))].get("seed") for k in keys}
    return out


def dominance(summary: dict, paper: dict) -> dict:
    """Where the seed median is at or below the paper's figure: per IAE axis and ISCI."""
    if "median" not in summary or not paper:
        return {}
    med = summary["median"]
    iae = {a: bool(med[f"iae_{a}"] <= paper["iae"][j]) for j, a in enumerate(DOF_NAMES)}
    return {"iae": iae, "isci": bool(med["isci"] <= paper["isci"]),
            "all": bool(all(iae.values()) and med["isci"] <= paper["isci"])}


def format_seed_tables(scenario: str, seeds_text: str, summaries: dict, paper: dict, *, markdown: bool) -> str:
    """Median and worst over the seeds beside the paper's row: IAE and ITAE per axis, then ISCI,
    IVCI and the chatter figure (text or Markdown)."""
    lines = []
    for idx, (title, unit) in (("iae", ("IAE", "m·s, rad·s")), ("itae", ("ITAE", "m·s², rad·s²"))):
        if markdown:
            lines += [f"#### {scenario}: {title} over seeds {seeds_text} (seed median and worst; {unit})", "",
                      "| controller | | " + " | ".join(DOF_NAMES) + " |", "|---|---|" + "---|" * 6]
        else:
            lines.append(f"== {scenario}: {title} over seeds {seeds_text} (median / worst) ==")
            lines.append(f"{'':16s}{'':8s}" + "".join(f"{a:>10s}" for a in DOF_NAMES))
        for c, s in summaries.items():
            lab = LABEL.get(c, c)
            if "median" not in s:
                lines.append(f"| {lab} | no run completed | |" if markdown else f"{lab:16s}no run completed")
                continue
            for which in ("median", "worst"):
                vals = [s[which][f"{idx}_{a}"] for a in DOF_NAMES]
                name = (f"**{lab}**" if which == "median" else "") if markdown else (lab if which == "median" else "")
                if markdown:
                    lines.append(f"| {name} | {which} | " + " | ".join(f"{v:.4g}" for v in vals) + " |")
                else:
                    lines.append(f"{name:16s}{which:8s}" + "".join(f"{v:10.4g}" for v in vals))
            if c in paper:
                pv = paper[c][idx]
                lines.append(("| paper | | " + " | ".join(f"{v:.4g}" for v in pv) + " |") if markdown
                             else f"{'  (paper)':24s}" + "".join(f"{v:10.4g}" for v in pv))
        lines.append("")
    if markdown:
        lines += [f"#### {scenario}: effort and PWM chatter over seeds {seeds_text} (median / worst)", "",
                  "| controller | ISCI | paper ISCI | IVCI | paper IVCI | PWM TV µs/s (mean over thrusters) | "
                  "at limit % (largest thruster) | runs failed |", "|---|---|---|---|---|---|---|---|"]
    else:
        lines.append(f"== {scenario}: effort and PWM chatter over seeds {seeds_text} (median / worst) ==")
        lines.append(f"{'':16s}{'ISCI':>20s}{'paper':>10s}{'IVCI':>22s}{'paper':>10s}{'TV us/s':>22s}{'at limit %':>15s}{'failed':>8s}")
    for c, s in summaries.items():
        if "median" not in s:
            continue
        md, wo = s["median"], s["worst"]
        pp = paper.get(c, {})
        cells = [f"{md['isci']:.4g} / {wo['isci']:.4g}", f"{pp.get('isci', '')}",
                 f"{md['ivci']:.5g} / {wo['ivci']:.5g}", f"{pp.get('ivci', '')}",
                 f"{md['tv_us_per_s_mean']:.4g} / {wo['tv_us_per_s_mean']:.4g}",
                 f"{100 * md['at_limit_share_max']:.3g} / {100 * wo['at_limit_share_max']:.3g}",
                 f"{len(s['failed'])}"]
        if markdown:
            lines.append(f"| {LABEL.get(c, c)} | " + " | ".join(cells) + " |")
        else:
            lines.append(f"{LABEL.get(c, c):16s}{cells[0]:>20s}{cells[1]:>10s}{cells[2]:>22s}{cells[3]:>10s}"
                         f"{cells[4]:>22s}{cells[5]:>15s}{cells[6]:>8s}")
    for c, s in summaries.items():
        d = dominance(s, paper.get(c, {}))
        if d:
            below = [a for a, v in d["iae"].items() if v]
            above = [a for a, v in d["iae"].items() if not v]
            txt = (f"{LABEL.get(c, c)}: seed-median IAE at or below the paper's on "
                   f"{', '.join(below) or 'no axis'}" + (f"; above on {', '.join(above)}" if above else "")
                   + f"; ISCI {'at or below' if d['isci'] else 'above'} the paper's")
            lines.append(("" if not markdown else "") + ("- " if markdown else "") + txt)
        if s.get("failed"):
            lines.append(("- " if markdown else "") + f"{LABEL.get(c, c)}: runs that did not complete: "
                         + ", ".join(f"seed {f['seed']} ({f['status']})" for f in s["failed"]))
    return "\n".join(lines)


def _run_seeds(args, scenarios, controllers, gmap, paper) -> int:
    from liva_fsw.app import engine
    from liva_fsw.core.controllers import gains_path
    from liva_fsw.sim.scenarios import load_scenario, scenario_gains
    try:
        seeds = engine.parse_seeds(args.seeds)
    except ValueError as exc:
        print(f"liva-fsw sim: {exc}", file=sys.stderr)
        return 2
    if args.plot:
        print("liva-fsw sim: --plot draws one run; use --seed N (not --seeds)", file=sys.stderr)
        return 2
    if args.current_feedforward is not None:
        print("liva-fsw sim: --current-feedforward with --seeds: set it in the gains file", file=sys.stderr)
        return 2
    specs = []
    for sname in scenarios:
        name, text = engine.scenario_text(sname)
        for c in controllers:
            gfile = gmap.get(c) or gains_path(c, scenario_gains(load_scenario(sname)))
            gt = Path(gfile).read_text()
            if args.gain_scale is not None:
                from liva_fsw.core.controllers import load_gains
                gt = scale_gains(load_gains(c, gfile), args.gain_scale).to_toml()
            for sd in seeds:
                specs.append(engine.run_spec(scenario=(name, text), controller=c, gains_toml=gt, seed=sd,
                                             duration_s=args.duration, reference=args.trajectory,
                                             vehicle=args.vehicle, tag=(name, c),
                                             thrust_model=None if args.thrust_model is None
                                             else args.thrust_model == "on"))

    def progress(done, total, el):
        if not args.quiet:
            print(f"  {done}/{total} runs, {el:.0f} s", file=sys.stderr, flush=True)

    with engine.cluster(args.scheduler, args.workers, quiet=args.quiet) as client:
        results = engine.run_many(client, specs, progress=progress)
    seeds_text = engine.format_seeds(seeds)
    out_json: dict = {}
    for sname in scenarios:
        name = engine.scenario_text(sname)[0]
        summ = {}
        for c in controllers:
            runs = [r for r in results if tuple(r["tag"]) == (name, c)]
            summ[c] = summarise(runs)
            summ[c]["runs"] = runs
            if paper.get(name, {}).get(c):
                summ[c]["paper"] = paper[name][c]
                summ[c]["at_or_below_paper"] = dominance(summ[c], paper[name][c])
        out_json[name] = summ
        if not args.json:
            print(format_seed_tables(name + (f" ({args.trajectory})" if args.trajectory else ""), seeds_text,
                                     summ, paper.get(name, {}), markdown=args.markdown))
            print()
    if args.json:
        for name in out_json:
            for c in out_json[name]:
                for r in out_json[name][c]["runs"]:
                    r["tag"] = list(r["tag"]) if r.get("tag") else r.get("tag")
        print(json.dumps({"seeds": seeds, "trajectory": args.trajectory, "results": out_json}, indent=2))
    return 0


def run(args) -> int:
    from liva_fsw.app.engine import figures
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.core.metrics import tracking_error
    from liva_fsw.sim.runner import simulate
    from liva_fsw.sim.scenarios import load_scenario, scenario_gains
    from liva_fsw.core.vehicle import load_vehicle

    scenarios = list(SCENARIO_SETS.get(args.scenario, (args.scenario,)))
    controllers = list(CONTROLLERS) if args.controller == "all" else [args.controller]
    for c in controllers:
        if c not in KINDS:
            print(f"liva-fsw sim: unknown controller {c!r}; one of {', '.join(KINDS)}, all", file=sys.stderr)
            return 2
    if not (0 < args.speed <= 1000):
        from liva_fsw.core.config import ConfigError
        raise ConfigError(None, "--speed", args.speed, "a factor in (0, 1000]")
    gmap = _gains_map(args.gains, controllers)
    if args.seeds is not None and args.seed is not None:
        print("liva-fsw sim: give --seed N or --seeds LIST, not both", file=sys.stderr)
        return 2
    logs: list[Path] = []
    paper = paper_rows() if (args.paper or args.markdown or args.seeds) else {}
    if args.seeds is not None:
        return _run_seeds(args, scenarios, controllers, gmap, paper)
    vehicle = load_vehicle(args.vehicle)
    ff = None if args.current_feedforward is None else args.current_feedforward == "on"
    out_json: dict = {}
    for sname in scenarios:
        sc = load_scenario(sname)
        if args.trajectory:
            sc = sc.with_(reference=args.trajectory)
        if args.thrust_model is not None:
            sc = sc.with_(thrust_model=args.thrust_model == "on")
        res, runs = {}, {}
        for c in controllers:
            g = scale_gains(load_gains(c, gmap.get(c), scenario=scenario_gains(sc)), args.gain_scale)
            r = simulate(sc, c, seed=args.seed, duration_s=args.duration, gains=g, vehicle=vehicle,
                         use_current_feedforward=ff, progress=not args.quiet and not args.json)
            if r.status != "ok":
                print(f"liva-fsw sim: {sc.name}/{c} stopped at t = {r.n * r.dt:.2f} s: {r.status}",
                      file=sys.stderr)
            fig = figures(r, sc, vehicle)
            res[c] = dict(fig, wall_s=round(r.wall_s, 3), simulated_s=round(r.n * r.dt, 3), seed=r.seed)
            runs[c] = r
            if args.log or args.serve:
                logs.append(_write_log(args, sc.name, c, r, vehicle, len(scenarios) * len(controllers)))
        label = sc.name + (f" ({args.trajectory})" if args.trajectory else "")
        out_json[sc.name] = res
        if args.markdown:
            print(format_markdown(label, res, paper.get(sc.name, {})))
            print()
        elif not args.json:
            print(format_tables(label, res, paper.get(sc.name)))
            print()
        if args.plot:
            from liva_fsw.app import plots
            from liva_fsw.app.engine import pwm_rails
            d = Path(args.plot)
            d.mkdir(parents=True, exist_ok=True)
            any_r = next(iter(runs.values()))
            sl = plots.decimate(any_r.n)
            fig_a = "9" if sc.reference.startswith("r1") else "11"
            fig_b = "10" if sc.reference.startswith("r1") else "12"
            written = [plots.plot_paths({LABEL[c]: r.log["eta"][sl] for c, r in runs.items()},
                                        any_r.log["ref"][sl], d / f"fig{fig_a}_{sc.name}_paths.png",
                                        f"{label}: path vs reference (Figure {fig_a})")]
            written.append(plots.plot_errors(any_r.t[sl], {LABEL[c]: tracking_error(r.log["eta"], r.log["ref"])[sl]
                                                            for c, r in runs.items()},
                                             d / f"fig{fig_b}_{sc.name}_errors.png",
                                             f"{label}: tracking errors (Figure {fig_b} e-h)"))
            rails = pwm_rails(vehicle)
            for c, r in runs.items():
                written.append(plots.plot_pwm(r.t[sl], r.log["pwm"][sl], vehicle.thruster_names,
                                              d / f"fig{fig_b}_{sc.name}_pwm_{c}.png",
                                              f"{label}: {LABEL[c]} PWM per thruster (Figure {fig_b} a-d)"))
                if res[c].get("chatter"):
                    written.append(plots.plot_pwm_chatter(r.t, r.log["pwm"], vehicle.thruster_names, res[c]["chatter"],
                                                          d / f"chatter_{sc.name}_{c}.png",
                                                          f"{label}: {LABEL[c]} PWM chatter", rails=rails))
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
