"""Thruster sweep on the bench (paper §2.5): PWM stepped through a range in both directions.

:func:`run_sweep` drives a ``ThrusterOutput`` (the simulated bench or the MAVLink ESC driver,
whichever the caller opens) and reads the bench instruments (``calib.bench_instruments``): ramp-rate
limited steps, settle, average force (eq. 18) and current over a window, every raw sample to a CSV
writer, abort on over-current or silent instruments, and neutral at the end, on Ctrl-C and on any
error, confirmed by what the board reports.  :func:`write_steps` writes the per-step averages that
the fit (:mod:`liva_fsw.calib.thruster_fit`) reads.  The command line is
``liva-fsw calib thrusters sweep`` (``liva_fsw.app.cli.calib_thrusters``).
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liva_fsw.calib.thruster_fit import duty_from_pwm

NEUTRAL_CONFIRM_US = 2.0    # the end of a sweep: a report within this of neutral on every channel confirms it


class SweepAbort(RuntimeError):
    """The sweep stopped itself (over-current, silent instruments); the thruster is at neutral."""


def new_readings(instruments, state: dict, now: float, silence_s: float, abort=SweepAbort) -> list:
    """The bench readings since ``state["last_t"]`` (``state``'s stamps updated); ``abort`` raised
    when the instruments have said nothing for ``silence_s`` (the sweep's and the step mode's check)."""
    new = instruments.since(state["last_t"])
    if new:
        state["last_t"] = new[-1].t
        state["last_rx"] = now
    elif now - state["last_rx"] > silence_s:
        raise abort(f"no reading from the bench instruments for {now - state['last_rx']:.2f} s "
                    f"(rejected lines: {instruments.rejected}, last: {instruments.last_reject})")
    return new


def sweep_plan(lo_us: float, hi_us: float, step_us: float, neutral_us: float) -> list[tuple[float, int]]:
    """PWM steps (value, direction): neutral -> hi (up), hi -> lo (down), lo -> neutral (up), so
    every interior PWM is visited once in each direction (hysteresis shows up)."""
    if not (lo_us < neutral_us < hi_us):
        raise ValueError(f"sweep range {lo_us:g}..{hi_us:g} us must contain neutral {neutral_us:g} us")
    if not step_us > 0:
        raise ValueError(f"step must be > 0, got {step_us:g}")
    up = np.arange(neutral_us, hi_us + 1e-9, step_us)
    if up[-1] < hi_us - 1e-9:
        up = np.append(up, hi_us)
    dn = np.arange(neutral_us, lo_us - 1e-9, -step_us)
    if dn[-1] > lo_us + 1e-9:
        dn = np.append(dn, lo_us)
    plan = [(float(p), +1) for p in up[1:]]
    plan += [(float(p), -1) for p in up[::-1][1:]] + [(float(p), -1) for p in dn[1:]]
    plan += [(float(p), +1) for p in dn[::-1][1:]]
    return plan


@dataclass
class SweepConfig:
    plan: list[tuple[float, int]]
    channel: int = 0
    settle_s: float = 1.5
    average_s: float = 2.0
    ramp_us_per_s: float = 400.0
    max_current_a: float = 30.0
    silence_s: float = 1.0          # no reading for this long -> abort
    min_samples: int = 3
    neutral_settle_s: float = 1.0
    tare_samples: int = 0           # > 0: tare the load cell at neutral before stepping
    poll_s: float = 0.01
    refresh_s: float = 0.05         # re-send the held command this often (keep-alive)
    confirm_timeout_s: float = 3.0  # wait this long for the board to report neutral at the end


@dataclass
class StepResult:
    pwm_us: float
    direction: int
    thrust_n: float
    thrust_std_n: float
    current_a: float
    current_std_a: float
    voltage_v: float
    n: int


@dataclass
class SweepResult:
    steps: list[StepResult] = field(default_factory=list)
    samples: int = 0
    aborted: str | None = None
    final_output_us: list[float] | None = None
    neutral_confirmed: bool | None = None   # None: the driver reports no outputs


RAW_COLUMNS = ["t_s", "pwm_us", "step", "direction", "phase", "reading", "force_cell_n", "thrust_n",
               "current_a", "voltage_v", "t_sensor_s"]
STEP_COLUMNS = ["pwm_us", "duty_pct", "direction", "thrust_n", "thrust_std_n", "current_a", "current_std_a",
                "voltage_v", "n_samples"]


def run_sweep(output, instruments, cfg: SweepConfig, raw_writer=None, progress=None, clock=time.monotonic) -> SweepResult:
    """Drive the sweep.  ``output`` is an open ``ThrusterOutput``, ``instruments`` an open
    ``BenchInstruments``.  Neutral is commanded at the end, on an abort, on KeyboardInterrupt and on
    any exception (re-raised after neutral).  Returns the per-step averages."""
    for name in ("ramp_us_per_s", "average_s", "max_current_a", "silence_s", "refresh_s", "poll_s"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"sweep: {name} must be a positive number, got {v!r}")
    if not (math.isfinite(cfg.settle_s) and cfg.settle_s >= 0):
        raise ValueError(f"sweep: settle_s must be >= 0, got {cfg.settle_s!r}")
    res = SweepResult()
    neutral = output.pwm_neutral.copy()
    lo, hi = output.pwm_min[cfg.channel], output.pwm_max[cfg.channel]
    bad = [p for p, _ in cfg.plan if not (lo <= p <= hi and math.isfinite(p))]
    if bad:
        raise ValueError(f"sweep step {bad[0]:g} us is outside the output's range {lo:g}..{hi:g} us")
    state = {"pwm": float(neutral[cfg.channel]), "step": -1, "dir": 0, "phase": "neutral", "last_t": clock(),
             "last_rx": clock()}

    def command(p: float) -> None:
        vec = neutral.copy()
        vec[cfg.channel] = p
        sent = output.command(vec)
        state["pwm"] = float(sent[cfg.channel])

    def pump(collect: list | None = None) -> None:
        new = new_readings(instruments, state, clock(), cfg.silence_s, SweepAbort)
        for s in new:
            res.samples += 1
            if raw_writer is not None:
                raw_writer.writerow([f"{s.t:.4f}", f"{state['pwm']:.1f}", state["step"], state["dir"], state["phase"],
                                     f"{s.reading:g}", f"{s.force_cell_n:.5f}", f"{s.thrust_n:.5f}",
                                     f"{s.current_a:.4f}", f"{s.voltage_v:.4f}", f"{s.t_sensor:.3f}"])
            if s.current_a > cfg.max_current_a:
                raise SweepAbort(f"over-current: {s.current_a:.2f} A > {cfg.max_current_a:g} A at "
                                 f"{state['pwm']:.0f} us")
            if not math.isfinite(s.thrust_n):
                raise SweepAbort("the load cell is not scaled (raw counts and no counts_per_n): "
                                 "run `liva-fsw calib thrusters loadcell` first and pass --loadcell")
            if collect is not None:
                collect.append(s)

    def wait(seconds: float, collect: list | None = None) -> None:
        # the command is repeated every refresh_s: output drivers (the MAVLink one) replace a stale
        # command by neutral, and a board may hold or drop a value that is not refreshed
        end = clock() + seconds
        last_cmd = clock()
        while True:
            pump(collect)
            now = clock()
            left = end - now
            if left <= 0:
                return
            if now - last_cmd >= cfg.refresh_s:
                command(state["pwm"])
                last_cmd = now
            time.sleep(min(cfg.poll_s, left))

    def ramp_to(target: float) -> None:
        state["phase"] = "ramp"
        t_last = clock()
        while state["pwm"] != target:
            time.sleep(cfg.poll_s)
            now = clock()
            dmax = cfg.ramp_us_per_s * (now - t_last)
            t_last = now
            cur = state["pwm"]
            command(cur + float(np.clip(target - cur, -dmax, dmax)))
            pump()

    try:
        command(float(neutral[cfg.channel]))
        state["phase"] = "neutral"
        wait(cfg.neutral_settle_s)
        if cfg.tare_samples > 0:
            state["phase"] = "tare"
            instruments.tare(cfg.tare_samples, timeout=max(5.0, 10 * cfg.silence_s))
            state["last_t"] = clock()
            state["last_rx"] = clock()
        for k, (p, d) in enumerate(cfg.plan):
            state["step"], state["dir"] = k, d
            ramp_to(p)
            state["phase"] = "settle"
            wait(cfg.settle_s)
            state["phase"] = "average"
            win: list = []
            wait(cfg.average_s, win)
            if len(win) < cfg.min_samples:
                raise SweepAbort(f"only {len(win)} readings in the {cfg.average_s:g} s window at {p:g} us "
                                 f"(need {cfg.min_samples})")
            f = np.array([s.thrust_n for s in win])
            i = np.array([s.current_a for s in win])
            v = np.array([s.voltage_v for s in win])
            st = StepResult(p, d, float(f.mean()), float(f.std(ddof=1)), float(i.mean()), float(i.std(ddof=1)),
                            float(v.mean()), len(win))
            res.steps.append(st)
            if progress is not None:
                progress(k, len(cfg.plan), st)
        state["phase"] = "end"
        ramp_to(float(neutral[cfg.channel]))
    except SweepAbort as exc:
        res.aborted = str(exc)
    finally:
        # whatever happened (end, abort, Ctrl-C, any exception): neutral, confirmed by what the
        # board reports it outputs (re-commanded until it does, up to confirm_timeout_s)
        res.neutral_confirmed = output.confirm_neutral(cfg.confirm_timeout_s, tol_us=NEUTRAL_CONFIRM_US,
                                                         poll_s=cfg.refresh_s)
        rep = output.output()
        res.final_output_us = [float(x) for x in (rep if rep is not None else output.last_commanded)]
    return res


def write_steps(path: str | Path, steps: list[StepResult], pmin: float, pneu: float, pmax: float,
                header_comment: str = "") -> None:
    """The per-step averages as CSV (``STEP_COLUMNS``; the input of the fit), with a ``#`` header."""
    with open(path, "w", newline="") as fh:
        for line in header_comment.splitlines():
            fh.write(f"# {line}\n")
        w = csv.writer(fh)
        w.writerow(STEP_COLUMNS)
        for s in steps:
            w.writerow([f"{s.pwm_us:.1f}", f"{float(duty_from_pwm(s.pwm_us, pmin, pneu, pmax)):.2f}", s.direction,
                        f"{s.thrust_n:.4f}", f"{s.thrust_std_n:.4f}", f"{s.current_a:.4f}", f"{s.current_std_a:.4f}",
                        f"{s.voltage_v:.3f}", s.n])
