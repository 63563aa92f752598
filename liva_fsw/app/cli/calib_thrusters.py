"""``liva-fsw calib thrusters loadcell|sweep|fit|step``: thruster identification on the bench (paper §2.5).

* ``loadcell`` -- tare and scale the load cell with a known weight; writes a small TOML file.
* ``sweep``    -- steps PWM through a range in both directions through a ``ThrusterOutput`` driver
  (``sim-bench``, the simulated bench, unless ``--driver`` names another: the MAVLink ESC driver on
  the real bench) and writes every raw sample and the per-step averages to CSV
  (:mod:`liva_fsw.calib.sweep`); exit code 3 when the sweep aborted, 4 when the board did not
  confirm neutral.
* ``step``     -- PWM steps through the same drivers and instruments as ``sweep``; fits the dead time,
  spin-up / spin-down time constants and slew limit (:mod:`liva_fsw.calib.step_response`) and
  writes them into the calibration file the plant and the vehicle use (``--calibration``).
* ``fit``      -- fits a sweep or a manufacturer's table (:mod:`liva_fsw.calib.thruster_fit`) and
  writes the calibration file the vehicle loads (:mod:`liva_fsw.core.thruster`); ``--plot`` draws Figure 4.

Bench errors (port, driver, instruments, load cell) print one line and exit with code 2.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import signal
import sys
import time
import tomllib
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from liva_fsw.app.cli.ranges import bounded

DEFAULT_NAMES = ("T1", "T2", "T3", "T4", "T5", "T6")
# The thruster output a sweep drives unless --driver names another: the simulated bench (the
# application's choice: a sweep on a fresh machine runs against the simulator).
DEFAULT_DRIVER = "sim-bench"
DEFAULT_MAX_CURRENT_A = 30.0     # a Blue Robotics Basic ESC


def _parse_opt(text: str) -> tuple[str, object]:
    key, eq, val = text.partition("=")
    if not eq or not key:
        raise argparse.ArgumentTypeError(f"--driver-opt expects KEY=VALUE, got {text!r}")
    try:
        v = tomllib.loads(f"v = {val}")["v"]
    except tomllib.TOMLDecodeError:
        v = val
    return key.strip(), v


def _make_output(args):
    from liva_fsw.core.registry import load
    opts = dict(args.driver_opt or [])
    opts.setdefault("pwm_min_us", args.pwm_min_us)
    opts.setdefault("pwm_neutral_us", args.pwm_neutral_us)
    opts.setdefault("pwm_max_us", args.pwm_max_us)
    if args.driver == DEFAULT_DRIVER:
        opts.setdefault("bench_channel", args.channel)
    return load("thrusters", args.driver)(opts)


def _to_us(v: float, args) -> float:
    if args.unit == "us":
        return float(v)
    from liva_fsw.calib.thruster_fit import _pwm_from_duty
    return float(_pwm_from_duty(np.array(float(v)), args.pwm_min_us, args.pwm_neutral_us, args.pwm_max_us))


def _loadcell_from_args(args):
    from liva_fsw.calib.bench_instruments import LoadCellCal, load_loadcell
    from dataclasses import replace
    cal = load_loadcell(args.loadcell) if args.loadcell else LoadCellCal()
    if args.l1_m is not None:
        cal = replace(cal, l1_m=args.l1_m)
    if args.l2_m is not None:
        cal = replace(cal, l2_m=args.l2_m)
    if args.reverse:
        cal = replace(cal, sign=-cal.sign)
    return cal


def _open_bench(args, output):
    from liva_fsw.calib.bench_instruments import BenchInstruments
    port = args.port
    if port is None:
        port = getattr(output, "serial_port", None)
        if port is None:
            raise SystemExit("liva-fsw calib thrusters: --port is required (the instruments' serial port)")
    return BenchInstruments(port, baudrate=args.baud, loadcell=_loadcell_from_args(args)).open()


def _clean_errors(name):
    """Bench errors (port, driver, instruments, load cell) become one line and exit code 2."""
    def deco(fn):
        def run(args):
            from liva_fsw.core.ports import DriverError
            try:
                return fn(args)
            except (OSError, DriverError, TimeoutError, ValueError, KeyError) as exc:
                print(f"liva-fsw calib thrusters {name}: error: {exc} (the thruster was commanded to neutral)",
                      file=sys.stderr)
                return 2
        run.__name__ = fn.__name__
        run.__doc__ = fn.__doc__
        return run
    return deco


@_clean_errors("sweep")
def cmd_sweep(args) -> int:
    from liva_fsw.calib.sweep import RAW_COLUMNS, SweepConfig, run_sweep, sweep_plan, write_steps
    lo, hi = _to_us(args.min, args), _to_us(args.max, args)
    if not (args.pwm_min_us <= lo < hi <= args.pwm_max_us):
        print(f"liva-fsw calib thrusters sweep: --min/--max = {lo:g}..{hi:g} us: a range inside "
              f"{args.pwm_min_us:g}..{args.pwm_max_us:g} us with min < max", file=sys.stderr)
        return 2
    step = args.step if args.unit == "us" else args.step / 100.0 * (args.pwm_max_us - args.pwm_neutral_us)
    try:
        plan = sweep_plan(lo, hi, step, args.pwm_neutral_us)
    except ValueError as exc:
        print(f"liva-fsw calib thrusters sweep: {exc}", file=sys.stderr)
        return 2
    def config(output):
        """The sweep's settings; the current limit: --max-current-a, else the rated current of
        the thruster under test when its driver knows it (the simulated bench's data file), else
        30 A (a Blue Robotics Basic ESC)."""
        limit = args.max_current_a
        if limit is None:
            limit = float(getattr(output, "rated_current_a", None) or DEFAULT_MAX_CURRENT_A)
        return SweepConfig(plan, channel=args.channel, settle_s=args.settle_s, average_s=args.average_s,
                           ramp_us_per_s=args.ramp_us_per_s, max_current_a=limit,
                           silence_s=args.silence_s, neutral_settle_s=args.settle_s,
                           tare_samples=0 if args.no_tare else args.tare_samples)
    out_dir = Path(args.output)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    raw_path = out_dir.with_name(out_dir.stem + "_raw.csv")
    est = len(plan) * (args.settle_s + args.average_s) + 2 * (hi - lo) / args.ramp_us_per_s
    print(f"sweep: {len(plan)} steps {lo:g}..{hi:g} us, step {step:g} us, ~{est:.0f} s; "
          f"raw samples -> {raw_path}; steps -> {out_dir}", file=sys.stderr)

    def progress(k, n, st):
        if not args.quiet:
            print(f"[{k + 1:4d}/{n}] {st.pwm_us:7.1f} us {'+' if st.direction > 0 else '-'}  thrust "
                  f"{st.thrust_n:+8.3f} N (sd {st.thrust_std_n:.3f})  current {st.current_a:6.2f} A  "
                  f"{st.voltage_v:5.2f} V  n={st.n}", file=sys.stderr, flush=True)

    old_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, on_term)
    except ValueError:          # not the main thread
        old_term = None
    output = bench = res = None
    try:
        output = _make_output(args)
        cfg = config(output)
        print(f"sweep: over-current limit {cfg.max_current_a:g} A"
              + ("" if args.max_current_a is not None else
                 " (the thruster's rated current)" if getattr(output, "rated_current_a", None) else
                 " (default; set --max-current-a to your ESC's rating)"), file=sys.stderr)
        output.open()
        bench = _open_bench(args, output)
        with open(raw_path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(RAW_COLUMNS)
            res = run_sweep(output, bench, cfg, w, progress)
    finally:
        try:
            if res is None and output is not None and output.is_open:   # failed outside run_sweep's own protection
                output.neutral()
        finally:
            if bench is not None:
                bench.close()
            if output is not None:
                output.close()
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
    made = ("made by: liva-fsw " + shlex.join(sys.argv[1:]) + "\n") if sys.argv[1:3] == ["calib", "thrusters"] else ""
    comment = (made + f"liva-fsw calib thrusters sweep: {datetime.now(timezone.utc).isoformat(timespec='seconds')}\n"
               f"driver {args.driver}, channel {args.channel}, settle {args.settle_s:g} s, average {args.average_s:g} s\n"
               f"instrument lines accepted {bench.accepted}, rejected {bench.rejected}")
    write_steps(out_dir, res.steps, args.pwm_min_us, args.pwm_neutral_us, args.pwm_max_us, comment)
    confirmed = {True: "neutral, confirmed by the board", False: "NEUTRAL NOT CONFIRMED by the board",
                 None: "neutral commanded; the driver reports no outputs"}[res.neutral_confirmed]
    print(f"sweep: {len(res.steps)} steps, {res.samples} raw samples, instrument lines rejected "
          f"{bench.rejected}; final output {res.final_output_us[args.channel]:g} us ({confirmed})", file=sys.stderr)
    if res.neutral_confirmed is False:
        print("sweep: WARNING: the board did not report neutral: cut the thruster's power", file=sys.stderr)
        return 4
    if res.aborted:
        print(f"sweep ABORTED: {res.aborted}; thruster at neutral; partial data in {out_dir}", file=sys.stderr)
        return 3
    return 0


@_clean_errors("step")
def cmd_step(args) -> int:
    """PWM steps, load-cell samples with their stamps, the dynamics fit, the calibration file."""
    from liva_fsw.calib.step_response import RAW_COLUMNS, StepConfig, default_plan, fit_steps, read_raw, run_steps
    if args.refit:
        steps = read_raw(args.refit)
        res = None
        print(f"step: refitting {len(steps)} steps from {args.refit}", file=sys.stderr)
    else:
        if args.steps:
            try:
                plan = [tuple(float(x) for x in part.split(":")) for part in args.steps.split(",")]
                if any(len(p) != 2 for p in plan):
                    raise ValueError
            except ValueError:
                print(f"liva-fsw calib thrusters step: --steps {args.steps!r}: FROM:TO pairs in us, comma separated "
                      "(e.g. 1500:1700,1700:1500)", file=sys.stderr)
                return 2
        else:
            plan = default_plan(args.pwm_neutral_us, args.pwm_min_us, args.pwm_max_us)
        cfg = StepConfig(plan, channel=args.channel, pre_s=args.pre_s, hold_s=args.hold_s,
                         max_current_a=args.max_current_a, silence_s=args.silence_s,
                         tare_samples=0 if args.no_tare else args.tare_samples)
        raw_path = Path(args.raw)
        raw_path.parent.mkdir(parents=True, exist_ok=True)
        print(f"step: {len(plan)} steps, {args.pre_s:g} s before and {args.hold_s:g} s after each "
              f"(~{len(plan) * (2 * args.pre_s + args.hold_s):.0f} s); raw samples -> {raw_path}", file=sys.stderr)

        def progress(k, n, rec):
            if not args.quiet:
                print(f"[{k + 1}/{n}] {rec.from_us:g} -> {rec.to_us:g} us: {len(rec.thrust_n)} samples, thrust "
                      f"{rec.thrust_n[:3].mean():+.2f} -> {rec.thrust_n[-5:].mean():+.2f} N", file=sys.stderr, flush=True)

        old_term = signal.getsignal(signal.SIGTERM)

        def on_term(signum, frame):
            raise KeyboardInterrupt
        try:
            signal.signal(signal.SIGTERM, on_term)
        except ValueError:
            old_term = None
        output = bench = res = None
        try:
            output = _make_output(args)
            if args.max_current_a is None:     # like the sweep: the thruster's own rating, else 30 A
                cfg.max_current_a = float(getattr(output, "rated_current_a", None) or DEFAULT_MAX_CURRENT_A)
            print(f"step: over-current limit {cfg.max_current_a:g} A"
                  + ("" if args.max_current_a is not None else
                     " (the thruster's rated current)" if getattr(output, "rated_current_a", None) else
                     " (default; set --max-current-a to your ESC's rating)"), file=sys.stderr)
            output.open()
            bench = _open_bench(args, output)
            with open(raw_path, "w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(RAW_COLUMNS)
                res = run_steps(output, bench, cfg, w, progress)
        finally:
            try:
                if res is None and output is not None and output.is_open:
                    output.neutral()
            finally:
                if bench is not None:
                    bench.close()
                if output is not None:
                    output.close()
                if old_term is not None:
                    signal.signal(signal.SIGTERM, old_term)
        confirmed = {True: "neutral, confirmed by the board", False: "NEUTRAL NOT CONFIRMED by the board",
                     None: "neutral commanded; the driver reports no outputs"}[res.neutral_confirmed]
        print(f"step: {len(res.steps)} steps, {res.samples} samples; final output "
              f"{res.final_output_us[args.channel]:g} us ({confirmed})", file=sys.stderr)
        if res.neutral_confirmed is False:
            print("step: WARNING: the board did not report neutral: cut the thruster's power", file=sys.stderr)
            return 4
        if res.aborted:
            print(f"step ABORTED: {res.aborted}; thruster at neutral; samples so far in {raw_path}", file=sys.stderr)
            return 3
        steps = res.steps
    fit = fit_steps(steps, time_base=args.time_base, instrument_delay_s=args.instrument_delay_s)
    for n in fit.notes:
        print(f"step: note: {n}", file=sys.stderr)
    slew = "none seen (inf)" if not math.isfinite(fit.slew_limit_n_per_s) else f"{fit.slew_limit_n_per_s:.4g} N/s"
    print(f"step fit ({fit.steps_used} steps, {fit.time_base} time stamps): dead time {1000 * fit.dead_time_s:.1f} ms, "
          f"spin-up time constant {1000 * fit.spin_up_time_constant_s:.1f} ms, spin-down "
          f"{1000 * fit.spin_down_time_constant_s:.1f} ms, slew limit {slew}, fit RMS {fit.rms_n:.3f} N")
    if args.json:
        Path(args.json).write_text(json.dumps(fit.summary(), indent=2, default=float) + "\n")
    if args.calibration:
        from liva_fsw.calib.step_response import write_dynamics
        from liva_fsw.core.config import load_toml
        from liva_fsw.core.thruster import load_thruster_model
        names = [n.strip() for n in args.thrusters.split(",") if n.strip()] if args.thrusters else \
            [n for t in load_toml(args.calibration).get("table", []) for n in t.get("thrusters", [])]
        made = "liva-fsw " + shlex.join(sys.argv[1:]) if sys.argv[1:3] == ["calib", "thrusters"] else \
            "liva-fsw calib thrusters step"
        src = (f"{made}: step response on {datetime.now(timezone.utc).isoformat(timespec='seconds')}, driver "
               f"{getattr(args, 'driver', '?')}, channel {getattr(args, 'channel', 0)}"
               + (f", refit of {args.refit}" if args.refit else ""))
        entry = write_dynamics(args.calibration, fit, names, src)
        allnames = tuple(n for t in load_toml(args.calibration).get("table", []) for n in t.get("thrusters", []))
        load_thruster_model(args.calibration, allnames)          # the vehicle's loader must accept it
        print(f"wrote the dynamics of {', '.join(entry['thrusters'])} into {args.calibration}", file=sys.stderr)
    return 0


@_clean_errors("loadcell")
def cmd_loadcell(args) -> int:
    from liva_fsw.calib.bench_instruments import save_loadcell
    output = _make_output(args)
    output.open()
    bench = None
    try:
        output.neutral()
        bench = _open_bench(args, output)
        auto = hasattr(output, "hang_mass")
        if not auto:
            input("tare: remove every weight from the load cell, thruster at neutral; press Enter ")
        time.sleep(0.2)
        cal = bench.tare(args.samples)
        print(f"tare: offset {cal.offset:.1f}", file=sys.stderr)
        if args.known_mass_kg is not None:
            if auto:
                output.hang_mass(args.known_mass_kg)
                time.sleep(0.3)
            else:
                input(f"scale: hang {args.known_mass_kg:g} kg on the load cell; press Enter ")
            cal = bench.scale_by_known_weight(args.known_mass_kg, args.samples)
            if auto:
                output.hang_mass(0.0)
            print(f"scale: {cal.counts_per_n:.3f} counts/N", file=sys.stderr)
        save_loadcell(cal, args.output, f"load cell calibration, {datetime.now(timezone.utc).isoformat(timespec='seconds')}\n"
                      f"made by: liva-fsw calib thrusters loadcell --known-mass-kg {args.known_mass_kg}")
        print(f"wrote {args.output}", file=sys.stderr)
    finally:
        output.neutral()
        if bench is not None:
            bench.close()
        output.close()
    return 0


def _fit_command(args) -> str:
    parts = ["liva-fsw", "calib", "thrusters", "fit", *args.tables]
    if args.output:
        parts += ["-o", args.output]
    if args.voltage is not None:
        parts += ["--voltage", f"{args.voltage:g}"]
    for g in args.thrusters or []:
        parts += ["--thrusters", g]
    if args.efficiency_tolerance != 0.10:
        parts += ["--efficiency-tolerance", f"{args.efficiency_tolerance:g}"]
    for k in ("pwm_min_us", "pwm_neutral_us", "pwm_max_us"):
        d = {"pwm_min_us": 1100.0, "pwm_neutral_us": 1500.0, "pwm_max_us": 1900.0}[k]
        if getattr(args, k) != d:
            parts += ["--" + k.replace("_", "-"), f"{getattr(args, k):g}"]
    return shlex.join(parts)


def cmd_fit(args) -> int:
    from liva_fsw.calib.thruster_fit import (TableError, calibration_table, fit_thruster, plot_figure4, read_table,
                                              round_trip_error, write_calibration)
    groups = [tuple(s.strip() for s in g.split(",") if s.strip()) for g in (args.thrusters or [])]
    if not groups:
        groups = [DEFAULT_NAMES] if len(args.tables) == 1 else []
    if len(groups) != len(args.tables):
        print(f"liva-fsw calib thrusters fit: {len(args.tables)} tables need {len(args.tables)} --thrusters "
              "groups (one per table, e.g. --thrusters T1,T2)", file=sys.stderr)
        return 2
    fits, tables, out_groups, report = [], [], [], []
    n_warn = 0
    rng = dict(pwm_min_us=args.pwm_min_us, pwm_neutral_us=args.pwm_neutral_us, pwm_max_us=args.pwm_max_us)
    for path, names in zip(args.tables, groups):
        try:
            tabs = read_table(path, voltage_v=args.voltage, **rng)
            if args.output and len(tabs) > 1:
                raise TableError(f"{path}: holds {len(tabs)} supply voltages ({', '.join(f'{t.voltage_v:g}' for t in tabs)} V): "
                                 "choose the one the vehicle runs at with --voltage")
            for tab in tabs:
                fit = fit_thruster(tab, efficiency_tolerance=args.efficiency_tolerance, **rng)
                ct = calibration_table(fit)
                summ = fit.summary()
                summ["thrusters"] = list(names)
                summ["round_trip"] = round_trip_error(fit, ct)
                summ["table_points"] = int(len(ct["pwm_us"]))
                summ["issues"] = [str(i) for i in fit.issues]
                report.append(summ)
                n_warn += sum(i.level == "warning" for i in fit.issues)
                for i in fit.issues:
                    print(f"{path} ({fit.voltage_v:g} V): {i}", file=sys.stderr)
                fits.append(fit)
                tables.append(ct)
                out_groups.append(names)
        except TableError as exc:
            print(f"liva-fsw calib thrusters fit: error: {exc}", file=sys.stderr)
            return 2
    for s in report:
        rt = s["round_trip"]
        print(f"{s['source']} @ {s['voltage_v']:g} V -> {','.join(s['thrusters'])}: deadband {s['deadband_us'][0]:g}.."
              f"{s['deadband_us'][1]:g} us, thrust {s['thrust_range_n'][0]:.2f}..{s['thrust_range_n'][1]:.2f} N, "
              f"fit RMS {s['fit_rms_n']:.4f} N = {s['fit_rms_pct_fs']:.3f} % FS (max {s['fit_max_abs_err_n']:.3f} N), "
              f"round trip max {max(rt['forward']['max_err_pct_fs'], rt['reverse']['max_err_pct_fs']):.4f} % FS, "
              f"efficient range {s['efficient_range_n'][0]:.2f}..{s['efficient_range_n'][1]:.2f} N "
              f"({s['efficient_pwm_us'][0]:g}..{s['efficient_pwm_us'][1]:g} us), largest efficient thrust "
              f"{s['largest_efficient_thrust_n']:.2f} N")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    if args.strict and n_warn:
        print(f"liva-fsw calib thrusters fit: {n_warn} warning(s) and --strict: no file written", file=sys.stderr)
        return 1
    if args.plot:
        for k, fit in enumerate(fits):
            p = Path(args.plot)
            if len(fits) > 1:
                p = p.with_name(f"{p.stem}_{k}_{fit.voltage_v:g}v{p.suffix or '.png'}")
            plot_figure4(fit, p)
            print(f"plot: {p}", file=sys.stderr)
    if args.output:
        write_calibration(args.output, fits, out_groups, tables, _fit_command(args),
                          (args.pwm_min_us, args.pwm_neutral_us, args.pwm_max_us))
        from liva_fsw.core.thruster import load_thruster_model
        names = tuple(n for g in out_groups for n in g)
        load_thruster_model(args.output, names)          # the vehicle's loader must accept it
        print(f"wrote {args.output} (thrusters {', '.join(names)})", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------------------

def _common_bench(p) -> None:
    p.add_argument("--driver", default=DEFAULT_DRIVER,
                   help=f"thruster-output driver (registry name; default {DEFAULT_DRIVER})")
    p.add_argument("--driver-opt", action="append", type=_parse_opt, metavar="KEY=VALUE",
                   help="driver option (TOML value), repeatable, e.g. time_constant_s=0.02")
    p.add_argument("--channel", type=bounded("--channel", 0, 31, integer=True), default=0, help="output channel the bench thruster is on (default 0)")
    p.add_argument("--port", help="instruments' serial port (default: the sim-bench's pty)")
    p.add_argument("--baud", type=bounded("--baud", 300, 4000000, integer=True), default=115200)
    p.add_argument("--loadcell", help="load-cell calibration file (from `loadcell`)")
    p.add_argument("--l1-m", type=bounded("--l1-m", 0.0, 10.0, lo_open=True), help="thruster arm about the pivot [m] (eq. 18; overrides the file)")
    p.add_argument("--l2-m", type=bounded("--l2-m", 0.0, 10.0, lo_open=True), help="load-cell arm about the pivot [m] (eq. 18)")
    p.add_argument("--reverse", action="store_true", help="flip the load cell's sign")
    _pwm_range(p)


def _pwm_range(p) -> None:
    p.add_argument("--pwm-min-us", type=bounded("--pwm-min-us", 500.0, 2500.0), default=1100.0)
    p.add_argument("--pwm-neutral-us", type=bounded("--pwm-neutral-us", 500.0, 2500.0), default=1500.0)
    p.add_argument("--pwm-max-us", type=bounded("--pwm-max-us", 500.0, 2500.0), default=1900.0)


def register(sub) -> None:
    p = sub.add_parser("thrusters", help="thruster identification: load-cell scale, PWM sweep, table fit, step response (paper §2.5)")
    tsub = p.add_subparsers(dest="thrusters_command", metavar="STEP")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    lc = tsub.add_parser("loadcell", help="tare and scale the load cell with a known weight")
    _common_bench(lc)
    lc.add_argument("--known-mass-kg", type=bounded("--known-mass-kg", 0.0, 1000.0, lo_open=True), help="mass hung on the load cell for the scale step")
    lc.add_argument("--samples", type=bounded("--samples", 1, 100000, integer=True), default=80)
    lc.add_argument("-o", "--output", required=True, help="load-cell calibration file to write (TOML)")
    lc.set_defaults(func=cmd_loadcell)

    sw = tsub.add_parser("sweep", help="step PWM through a range in both directions, measure thrust and current")
    _common_bench(sw)
    sw.add_argument("--unit", choices=("us", "duty"), default="us", help="unit of --min/--max/--step: us or duty %% (signed)")
    sw.add_argument("--min", type=bounded("--min", -100.0, 2500.0, unit="us (or % with --unit pct)"), default=1100.0)
    sw.add_argument("--max", type=bounded("--max", -100.0, 2500.0, unit="us (or % with --unit pct)"), default=1900.0)
    sw.add_argument("--step", type=bounded("--step", 0.1, 1000.0, unit="us"), default=20.0)
    sw.add_argument("--settle-s", type=bounded("--settle-s", 0.0, 600.0), default=1.5, help="settle time at each step (default 1.5 s)")
    sw.add_argument("--average-s", type=bounded("--average-s", 0.0, 600.0, lo_open=True), default=2.0, help="averaging window (default 2 s)")
    sw.add_argument("--ramp-us-per-s", type=bounded("--ramp-us-per-s", 0.0, 100000.0, lo_open=True, unit="us/s"), default=400.0, help="PWM ramp-rate limit (default 400 us/s)")
    sw.add_argument("--max-current-a", type=bounded("--max-current-a", 0.0, 500.0, lo_open=True), default=None,
                    help="abort above this current (default: the thruster's rated current when its driver knows it, "
                         "the simulated bench's 40 A; else 30 A)")
    sw.add_argument("--silence-s", type=bounded("--silence-s", 0.0, 600.0, lo_open=True), default=1.0, help="abort if the instruments are silent this long")
    sw.add_argument("--tare-samples", type=bounded("--tare-samples", 1, 100000, integer=True), default=40, help="tare at neutral before stepping (samples)")
    sw.add_argument("--no-tare", action="store_true")
    sw.add_argument("--quiet", action="store_true", help="no per-step progress lines")
    sw.add_argument("-o", "--output", required=True, help="per-step CSV (raw samples go to NAME_raw.csv)")
    sw.set_defaults(func=cmd_sweep)

    stp = tsub.add_parser("step", help="PWM steps: fit dead time, spin-up/down time constants and slew limit, "
                                       "write them into the calibration file")
    _common_bench(stp)
    stp.add_argument("--steps", help="FROM:TO pairs in us, comma separated (default: up/down from rest both ways, "
                                     "a full step, a step between running speeds)")
    stp.add_argument("--pre-s", type=bounded("--pre-s", 0.0, 600.0), default=1.0, help="hold each step's start this long first (default 1 s)")
    stp.add_argument("--hold-s", type=bounded("--hold-s", 0.0, 600.0, lo_open=True), default=1.5, help="record this long after each step (default 1.5 s)")
    stp.add_argument("--max-current-a", type=bounded("--max-current-a", 0.0, 500.0, lo_open=True), default=None,
                     help="abort above this current (default: the thruster's rated current when its driver knows it, else 30 A)")
    stp.add_argument("--silence-s", type=bounded("--silence-s", 0.0, 600.0, lo_open=True), default=1.0, help="abort if the instruments are silent this long")
    stp.add_argument("--tare-samples", type=bounded("--tare-samples", 1, 100000, integer=True), default=40, help="tare at neutral first (samples)")
    stp.add_argument("--no-tare", action="store_true")
    stp.add_argument("--time-base", choices=("sensor", "host"), default="sensor",
                     help="sample times: the microcontroller's stamps mapped to the host clock (default) or reception")
    stp.add_argument("--instrument-delay-s", type=bounded("--instrument-delay-s", 0.0, 1.0), default=0.0,
                     help="the load-cell amplifier's own delay, subtracted from the dead time (default 0)")
    stp.add_argument("--raw", default="step_raw.csv", help="every sample to this CSV (default step_raw.csv)")
    stp.add_argument("--refit", metavar="RAW_CSV", help="fit a raw CSV of an earlier run instead of stepping")
    stp.add_argument("--calibration", metavar="FILE",
                     help="write the dynamics into this calibration file (e.g. liva_fsw/data/thrusters.toml)")
    stp.add_argument("--thrusters", help="thrusters the measured one stands for, comma separated "
                                         "(default: every thruster of --calibration)")
    stp.add_argument("--json", help="write the fit report as JSON")
    stp.add_argument("--quiet", action="store_true")
    stp.set_defaults(func=cmd_step)

    ft = tsub.add_parser("fit", help="fit PWM <-> thrust <-> current tables and write the calibration file")
    ft.add_argument("tables", nargs="+", help="sweep CSV(s) or manufacturer table(s)")
    ft.add_argument("-o", "--output", help="calibration file to write (TOML, loaded by the vehicle)")
    ft.add_argument("--voltage", type=bounded("--voltage", 0.0, 1000.0, lo_open=True, unit="V"), help="supply voltage to use (required for a multi-voltage table with -o)")
    ft.add_argument("--thrusters", action="append", help="thrusters a table describes, comma separated, one per table "
                    "(default for one table: T1..T6)")
    ft.add_argument("--efficiency-tolerance", type=bounded("--efficiency-tolerance", 0.0, 1.0), default=0.10,
                    help="efficient range: thrust per watt within this fraction of the propeller law (default 0.10)")
    ft.add_argument("--plot", help="draw Figure 4 to this PNG")
    ft.add_argument("--json", help="write the fit report as JSON")
    ft.add_argument("--strict", action="store_true", help="treat warnings as errors (no file written)")
    _pwm_range(ft)
    ft.set_defaults(func=cmd_fit)
