"""``liva-fsw log``: what a flight log says (both formats: the typed log and the first JSON one).

    liva-fsw log info FLIGHT.mcap [--json]        channels, schemas, rates, sizes; cut short or not
    liva-fsw log metrics FLIGHT.mcap [--json]     the paper's metrics (IAE/ITAE per axis, ISCI, IVCI)
    liva-fsw log plot FLIGHT.mcap --out DIR       Figures 9-12 style plots, and a PNG of each scene channel
    liva-fsw log recover FLIGHT.mcap [OUT.mcap]   rewrite a log cut short (SIGKILL) with its index
                                                  (no OUT: in place)

Metrics use the first mission.  A typed log carries them: the daemon accumulates them tick by tick
and writes them once a second and when the mission ends (``/liva/metrics``); a log cut short gives
those of its last second and says so.  A log of the first format has every tick: they are put on
the nominal control-rate grid (a real-time log's stamps jitter by microseconds) and the metrics
computed.  ``e_real = eta - r`` is taken from the true state when the log has it (simulated
backend), otherwise from the estimate eta_hat (a vehicle log: the truth is not known), and the
report says which.
"""
from __future__ import annotations

import json
import sys

import numpy as np

from liva_fsw.core.constants import DOF_NAMES


def register(sub) -> None:
    p = sub.add_parser("log", help="flight logs: info, metrics, plots, recovery")
    s = p.add_subparsers(dest="log_command", metavar="ACTION")
    i = s.add_parser("info", help="channels, schemas, message rates and sizes of a log")
    i.add_argument("file")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_info)
    m = s.add_parser("metrics", help="the paper's metrics of a flight")
    m.add_argument("file")
    m.add_argument("--json", action="store_true")
    m.set_defaults(func=cmd_metrics)
    pl = s.add_parser("plot", help="Figures 9-12 style plots of a flight and a PNG of each scene channel")
    pl.add_argument("file")
    pl.add_argument("--out", required=True, help="directory for the PNG files")
    pl.set_defaults(func=cmd_plot)
    r = s.add_parser("recover", help="rewrite a truncated log as a complete MCAP file")
    r.add_argument("file")
    r.add_argument("out", nargs="?", help="output file (default: rewrite FILE in place)")
    r.set_defaults(func=cmd_recover)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _read(path, *, scene: bool = False):
    from liva_fsw.app.log.reader import read_flight
    return read_flight(path, scene=scene)


def _mission_bounds(t_mission: np.ndarray) -> np.ndarray:
    """Indexes of the first contiguous mission (t_mission >= 0, not restarting)."""
    idx = np.flatnonzero(t_mission >= 0)
    if len(idx) == 0:
        return idx
    tm = t_mission[idx]
    breaks = np.nonzero((np.diff(tm) < 0) | (np.diff(idx) > 1))[0]
    n = breaks[0] + 1 if len(breaks) else len(idx)
    return idx[:n]


def mission_arrays(path, fl=None) -> tuple[dict, dict]:
    """Per-tick arrays of the first mission and facts about the log.  Typed log: ``t_mission``,
    ``eta_*``, ``r``, ``e`` at the state rate; ``t_control``, ``thrust_n``, ``u_thruster``, ``pwm_us``,
    ``F_hat`` at the control rate.  First format: every array on the control-rate grid."""
    fl = fl or _read(path)
    meta = fl.config
    info = {"file": str(path), "truncated": fl.truncated, "format": fl.format, "events": len(fl.events),
            "metadata": meta, "error": fl.error}
    K_T = np.array(json.loads(meta["K_T"])) if "K_T" in meta else np.full(6, 40.0)
    if fl.legacy is not None:
        return _legacy_arrays(path, fl, info, K_T)
    st = fl.state
    idx = _mission_bounds(st["t_mission"].astype(float)) if len(st) else np.zeros(0, int)
    if len(idx) < 2:
        raise ValueError(f"{path}: no mission in this log ({len(fl.control)} control ticks"
                         + (", cut short" if fl.truncated else "") + ")")
    s = st[idx]
    t_abs = fl.state_t[idx]
    a = {"t_mission": s["t_mission"].astype(float), "t_abs": t_abs}
    for k in ("eta_meas", "eta_hat", "eta_dot_hat", "r", "r_dot", "e", "e_real", "eta_true", "u", "tau_c",
              "pwm_out_us"):
        a[k] = s[k].astype(float)
    if np.all(np.isnan(a["eta_true"])):
        del a["eta_true"], a["e_real"]
    c0, c1 = np.searchsorted(fl.control_t, [t_abs[0] - 1e-9, t_abs[-1] + 1e-9])
    c = fl.control[c0:c1]
    a["t_control"] = fl.control_t[c0:c1] - t_abs[0] + a["t_mission"][0]
    a["thrust_n"] = c["thrust_n"].astype(float)
    a["u_thruster"] = a["thrust_n"] / K_T
    a["pwm_us"] = c["pwm_us"].astype(float)
    a["F_hat"] = c["f_hat"].astype(float)
    rate = float(meta.get("control_rate_hz", 0) or 0) or 1.0 / float(np.median(np.diff(fl.control_t)))
    info["rate_hz"] = rate
    info["state_rate_hz"] = 1.0 / float(np.median(np.diff(t_abs)))
    info["source"] = "true state (simulated backend)" if "eta_true" in a else "estimate eta_hat (no truth in log)"
    info["mission_s"] = float(a["t_mission"][-1] - a["t_mission"][0] + 1.0 / info["state_rate_hz"])
    return a, info


def _legacy_arrays(path, fl, info, K_T) -> tuple[dict, dict]:
    lc = fl.legacy
    a = lc.arrays(mission_only=True)
    if not a or len(a["t_mission"]) < 2:
        raise ValueError(f"{path}: no mission in this log ({len(lc.ticks)} ticks"
                         + (", truncated" if lc.truncated else "") + ")")
    meta = info["metadata"]
    info["ticks_total"] = len(lc.ticks)
    rate = float(meta.get("control_rate_hz", 0) or 0) or 1.0 / float(np.median(np.diff(a["t_mission"])))
    tm = a["t_mission"]
    breaks = np.nonzero(np.diff(tm) < 0)[0]
    n = breaks[0] + 1 if len(breaks) else len(tm)
    a = {k: v[:n] for k, v in a.items()}
    tm = a["t_mission"]
    dt = 1.0 / rate
    grid = np.arange(0, int(np.floor((tm[-1] - tm[0]) / dt + 1e-6)) + 1) * dt + tm[0]
    if len(grid) == len(tm) and np.allclose(grid, tm, atol=1e-7):
        out = dict(a)
        out["t_mission"] = grid
    else:
        out = {"t_mission": grid, "mode": a["mode"][np.searchsorted(tm, grid).clip(0, len(tm) - 1)]}
        for k, v in a.items():
            if isinstance(v, np.ndarray) and v.dtype.kind == "f" and k != "t_mission":
                out[k] = np.interp(grid, tm, v) if v.ndim == 1 else np.stack(
                    [np.interp(grid, tm, v[:, j]) for j in range(v.shape[1])], axis=1)
    info["rate_hz"] = rate
    info["source"] = "true state (simulated backend)" if "eta_true" in out else "estimate eta_hat (no truth in log)"
    info["mission_s"] = float(out["t_mission"][-1] - out["t_mission"][0] + dt)
    out["u_thruster"] = out["thrust_n"] / K_T
    out["t_control"] = out["t_mission"]
    out["F_hat"] = out.get("F_hat")
    return out, info


def flight_metrics(path) -> dict:
    """The first mission's metrics: accumulated in flight (typed log) or computed from the ticks
    (first format).  ValueError when there is no mission."""
    from liva_fsw.core import metrics as M

    fl = _read(path)
    md = fl.config
    head = {"file": str(path), "format": fl.format, "controller": md.get("controller", ""),
            "scenario": md.get("scenario", ""), "seed": md.get("seed", ""), "clock": md.get("clock", ""),
            "truncated": fl.truncated}
    if fl.legacy is None:
        mt = fl.metrics
        if len(mt) == 0:
            raise ValueError(f"{path}: no mission metrics in this log ({len(fl.control)} control ticks"
                             + (", cut short: " + fl.describe_cut() if fl.truncated else "") + ")")
        first = mt[mt["mission"] == mt["mission"].min()]
        m = first[-1]
        final = bool(m["final"])
        src = "accumulated in flight" + ("" if final else f" up to t_mission = {float(m['t_mission']):.1f} s "
                                                         "(the log ends before the mission does)")
        return {**head, "rate_hz": float(m["rate_hz"]), "mission_s": float(m["mission_s"]),
                "error_source": "true state (simulated backend)" if m["truth"] else "estimate eta_hat (no truth in log)",
                "metrics_source": src, "mission_complete": bool(m["complete"]), "final": final,
                "missions": int(mt["mission"].max()),
                "iae": dict(zip(DOF_NAMES, map(float, m["iae"]))), "itae": dict(zip(DOF_NAMES, map(float, m["itae"]))),
                "isci": float(m["isci"]), "ivci": float(m["ivci"])}
    a, info = mission_arrays(path, fl)
    t = a["t_mission"] - a["t_mission"][0]
    eta = a["eta_true"] if "eta_true" in a else a["eta_hat"]
    met = M.paper_metrics(t, eta, a["r"], a["u_thruster"])
    md = info["metadata"]
    ch = flight_chatter(a, md)
    if ch is not None:
        met["chatter"] = ch
    return {**head, "rate_hz": info["rate_hz"], "mission_s": info["mission_s"], "error_source": info["source"],
            "metrics_source": "computed from the logged ticks", **met}


def flight_chatter(a: dict, meta: dict) -> dict | None:
    """The PWM chatter figure of a flight (``liva_fsw.core.metrics.pwm_chatter``) from the log's
    per-tick PWM and its times (``t_control``: the control rate in a typed log, whose state is decimated).  The rails are the log's ``pwm_rails_us`` metadata when the
    daemon wrote them, else the shipped vehicle's (the calibration's PWM for the allocator's
    thrust limits, as ``liva-fsw sim`` reports)."""
    from liva_fsw.core import metrics as M
    pwm = a.get("pwm_us")
    if pwm is None or len(pwm) < 2 or not np.all(np.isfinite(pwm)):
        return None
    if "pwm_rails_us" in meta:
        lo, hi = (np.asarray(v, float) for v in json.loads(meta["pwm_rails_us"]))
        rails = "log metadata"
    else:
        from liva_fsw.app.engine import pwm_rails
        from liva_fsw.core.vehicle import load_vehicle
        lo, hi = pwm_rails(load_vehicle())
        rails = "the shipped vehicle's"
    names = [f"T{i + 1}" for i in range(pwm.shape[1])]
    lo = np.broadcast_to(lo, (pwm.shape[1],)) if np.ndim(lo) == 0 or len(lo) == pwm.shape[1] else lo[:pwm.shape[1]]
    hi = np.broadcast_to(hi, (pwm.shape[1],)) if np.ndim(hi) == 0 or len(hi) == pwm.shape[1] else hi[:pwm.shape[1]]
    c = M.pwm_chatter(a["t_control"], pwm, lo, hi, names)       # PWM at the control rate, with its times
    c["rails_from"] = rails
    return c


def format_metrics(m: dict) -> str:
    lines = [f"flight {m.get('file')}: {m.get('controller', '')} / {m.get('scenario', '')} seed {m.get('seed', '')}, "
             f"{m['mission_s']:.1f} s mission at {m['rate_hz']:g} Hz ({m.get('clock', '')} clock); e_real from {m['error_source']}"
             + (" [log cut short]" if m.get("truncated") else "")]
    if m.get("metrics_source"):
        lines.append(f"metrics {m['metrics_source']}")
    lines.append("        " + "".join(f"{a:>10}" for a in DOF_NAMES))
    lines.append("IAE     " + "".join(f"{m['iae'][a]:10.4g}" for a in DOF_NAMES))
    lines.append("ITAE    " + "".join(f"{m['itae'][a]:10.4g}" for a in DOF_NAMES))
    lines.append(f"ISCI {m['isci']:.4g}   IVCI {m['ivci']:.4g}")
    if m.get("chatter"):
        c = m["chatter"]
        lines.append("PWM TV us/s " + "  ".join(f"{k} {v:.4g}" for k, v in c["tv_us_per_s"].items())
                     + f"   (mean {c['tv_us_per_s_mean']:.4g})")
        lines.append("at a rail %  " + "  ".join(f"{k} {100 * v:.3g}" for k, v in c["at_limit_share"].items())
                     + f"   (largest {100 * c['at_limit_share_max']:.3g})")
    if "timing" in m:
        tm = m["timing"]
        lines.append(f"loop: {tm.get('ticks', 0)} ticks, overruns {tm.get('overruns', 0)}, skipped {tm.get('skipped', 0)}, "
                     f"compute median {tm.get('compute_median_us', 0):.0f} us")
    if "neutral_confirmed" in m:
        lines.append(f"exit: {m.get('stop_reason')}; neutral PWM {'confirmed' if m['neutral_confirmed'] else 'NOT confirmed'}")
    lg = m.get("log")
    if isinstance(lg, dict) and lg.get("state") not in (None, "off", "closed"):
        lines.append(f"log: {lg.get('state')} {lg.get('error', '')}".rstrip())
    return "\n".join(lines)


def _fail(cmd: str, exc: Exception) -> int:
    print(f"liva-fsw log {cmd}: {exc}", file=sys.stderr)
    return 1


def log_info(fl) -> dict:
    dur = max(fl.t_last - fl.t_first, 1e-9)
    chans = {}
    for topic, c in sorted(fl.channels.items()):
        chans[topic] = {**c, "rate_hz": round(c["messages"] / dur, 3) if dur > 1e-6 else None}
    import os
    size = os.path.getsize(fl.path)
    return {"file": fl.path, "format": fl.format, "cut_short": fl.truncated, "stopped_at": fl.error,
            "bytes": size, "span_s": dur, "bytes_per_min": size / dur * 60 if dur > 1e-6 else None,
            "events": len(fl.events), "channels": chans, "metadata": fl.metadata}


def cmd_info(args) -> int:
    try:
        fl = _read(args.file)
    except (OSError, ValueError) as exc:
        return _fail("info", exc)
    inf = log_info(fl)
    if args.json:
        print(json.dumps(inf, indent=2, default=str))
        return 0
    print(f"{inf['file']}: {inf['format']}, {inf['bytes'] / 1e6:.2f} MB over {inf['span_s']:.1f} s"
          + (f" ({inf['bytes_per_min'] / 1e6:.2f} MB/min)" if inf["bytes_per_min"] else "")
          + (f"; CUT SHORT ({inf['stopped_at']})" if inf["cut_short"] else ""))
    print(f"{'topic':32s} {'schema':30s} {'encoding':9s} {'messages':>9s} {'rate Hz':>9s} {'payload MB':>11s}")
    for topic, c in inf["channels"].items():
        rate = f"{c['rate_hz']:.2f}" if c.get("rate_hz") is not None else "-"
        print(f"{topic:32s} {c['schema']:30s} {c['encoding']:9s} {c['messages']:9d} {rate:>9s} {c['bytes'] / 1e6:11.3f}")
    if fl.truncated:
        print(fl.describe_cut())
    return 0


def cmd_metrics(args) -> int:
    try:
        m = flight_metrics(args.file)
    except (OSError, ValueError) as exc:
        return _fail("metrics", exc)
    print(json.dumps(m, indent=2) if args.json else format_metrics(m))
    if m.get("truncated") and not args.json:
        print(_read(args.file).describe_cut(), file=sys.stderr)
    return 0


def cmd_plot(args) -> int:
    """Figures 9-12 style plots of the mission (liva_fsw.app.plots, as ``liva-fsw sim --plot``), and
    for a typed log a PNG of each scene channel (liva_fsw.app.plots_scene)."""
    from pathlib import Path

    from liva_fsw.app import plots
    from liva_fsw.core.metrics import tracking_error

    try:
        fl = _read(args.file, scene=True)
        a, info = mission_arrays(args.file, fl)
    except (OSError, ValueError) as exc:
        return _fail("plot", exc)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t = a["t_mission"] - a["t_mission"][0]
    eta = a["eta_true"] if "eta_true" in a else a["eta_hat"]
    r = a["r"]
    ctrl = info["metadata"].get("controller", "")
    u = a["u_thruster"]
    tc = a["t_control"] - a["t_mission"][0]
    files = [
        plots.plot_paths({ctrl or "vehicle": eta}, r, out / "trajectory_3d.png",
                         "Trajectory tracking in operational space"),
        plots.plot_inputs(tc, u, [f"T{i + 1}" for i in range(u.shape[1])], out / "control_inputs.png",
                          f"Control inputs per thruster ({ctrl})", label="u_{}", ylim=(-1.1, 1.1)),
        plots.plot_errors(t, {ctrl or "vehicle": tracking_error(eta, r)}, out / "tracking_errors.png",
                          f"Tracking errors e_real = eta - r ({ctrl}; {info['source']})", degrees=True),
        plots.plot_axes(t, r, eta, out / "axes.png", "Reference and state per axis"),
    ]
    if fl.legacy is None:
        from liva_fsw.app import plots_scene
        files += plots_scene.render_all(fl, out)
    ch = flight_chatter(a, info["metadata"])
    if ch is not None:
        from liva_fsw.app.engine import pwm_rails
        from liva_fsw.core.vehicle import load_vehicle
        files.append(plots.plot_pwm_chatter(tc, a["pwm_us"], list(ch["tv_us_per_s"]), ch, out / "pwm_chatter.png",
                                            f"PWM per thruster ({ctrl})", rails=pwm_rails(load_vehicle())))
    for f in files:
        print(f)
    if fl.truncated:
        print(fl.describe_cut(), file=sys.stderr)
    return 0


def cmd_recover(args) -> int:
    from liva_fsw.app.log.reader import is_complete, recover, recover_in_place
    try:
        if args.out is None:
            if is_complete(args.file):
                print(f"{args.file}: complete already (it has its summary); nothing to do")
                return 0
            c = recover_in_place(args.file)
        else:
            c = recover(args.file, args.out)
    except (OSError, ValueError) as exc:
        return _fail("recover", exc)
    print(f"{c.dst}: rewritten from {args.file}, {c.messages} messages"
          + (f" (the source was cut short: {c.error})" if c.truncated else " (the source was complete)"))
    return 0
