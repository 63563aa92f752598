"""Thruster step response on the bench: dead time, spin-up / spin-down time constants and slew
limit from load-cell samples (the dynamics the plant and the vehicle use,
:class:`liva_fsw.core.thruster.ThrusterDynamics`).

:func:`run_steps` drives a ``ThrusterOutput`` (the simulated bench, or the MAVLink ESC driver on a
real bench) through PWM steps and records every load-cell sample with its stamps (the bench
instruments' line protocol, :mod:`liva_fsw.calib.bench_instruments`: the host's reception time and
the microcontroller's ``t_ms``) and the time each new command went out (``ThrusterOutput.sent()``).
Safety as in the sweep: over-current and silent instruments abort, and every way out ends in
neutral confirmed by what the board reports.

:func:`fit_steps` fits the model, all steps at once (scipy ``least_squares``): per step its start
and end thrust, shared by all steps the dead time T_d, the spin-up and spin-down time constants and
the slew limit S.  For a step from F0 to F1, with e = |F1 - F| the distance still to go,

    t < t_cmd + T_d:  F = F0
    then              de/dt = -min(e / tau, S),  tau = tau_up while |F| grows, tau_down while it falls

which has a closed form (a ramp at S while e > S tau, then an exponential), so the fit is fast
and has no integration error.  Time: the microcontroller's stamps mapped onto the host clock by the
lower envelope of (host reception - sensor stamp), so a late read on a loaded host does not shift a
sample; whole-millisecond stamps get half a millisecond.  What the fit calls the dead time is
command-on-the-wire to load cell: on a real bench it includes the board's apply latency and the
load-cell amplifier's own delay (``instrument_delay_s`` is subtracted).
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field

import numpy as np

from liva_fsw.calib.sweep import new_readings

NEUTRAL_CONFIRM_US = 2.0


class StepAbort(RuntimeError):
    """The step test stopped itself (over-current, silent instruments); the thruster is at neutral."""


def default_plan(neutral_us: float, lo_us: float, hi_us: float, *, small_us: float = 200.0) -> list[tuple[float, float]]:
    """Steps (from, to) [us]: from rest up and back to rest both ways, a full-range step up and down
    (where a slew limit shows), and a step between two running speeds."""
    n = float(neutral_us)
    s = min(small_us, hi_us - n, n - lo_us)
    return [(n, n + s), (n + s, n), (n, n - s), (n - s, n), (n, hi_us), (hi_us, n),
            (n + 0.5 * s, min(hi_us, n + 1.5 * s)), (min(hi_us, n + 1.5 * s), n + 0.5 * s)]


@dataclass
class StepConfig:
    steps: list[tuple[float, float]]
    channel: int = 0
    pre_s: float = 1.0              # settle this long at the step's start before the baseline
    baseline_s: float = 0.3         # record the settled start this long before the step
    hold_s: float = 1.5             # record this long after the step
    refresh_s: float = 0.02         # re-send the held command this often (keep-alive)
    poll_s: float = 0.002
    max_current_a: float = 30.0
    silence_s: float = 1.0
    tare_samples: int = 40
    confirm_timeout_s: float = 3.0


@dataclass
class StepRecord:
    from_us: float
    to_us: float
    t_cmd: float                    # when the new command went out (host clock)
    t_host: np.ndarray              # sample reception times (host clock)
    t_sensor: np.ndarray            # the microcontroller's stamps [s]
    thrust_n: np.ndarray
    current_a: np.ndarray


@dataclass
class StepRun:
    steps: list[StepRecord] = field(default_factory=list)
    samples: int = 0
    aborted: str | None = None
    neutral_confirmed: bool | None = None
    final_output_us: list[float] | None = None


RAW_COLUMNS = ["step", "from_us", "to_us", "t_cmd_s", "t_s", "t_sensor_s", "thrust_n", "current_a"]


def run_steps(output, instruments, cfg: StepConfig, raw_writer=None, progress=None, clock=time.monotonic) -> StepRun:
    """Drive the steps and record them.  Neutral at the end, on an abort, on KeyboardInterrupt and
    on any exception (re-raised after neutral), confirmed by what the board reports."""
    for name in ("pre_s", "baseline_s", "hold_s", "refresh_s", "poll_s", "max_current_a", "silence_s"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"step: {name} must be a positive number, got {v!r}")
    lo, hi = output.pwm_min[cfg.channel], output.pwm_max[cfg.channel]
    for a, b in cfg.steps:
        for p in (a, b):
            if not (math.isfinite(p) and lo <= p <= hi):
                raise ValueError(f"step {a:g} -> {b:g} us: {p:g} us is outside the output's range {lo:g}..{hi:g} us")
        if a == b:
            raise ValueError(f"step {a:g} -> {b:g} us: a step must change the PWM")
    neutral = output.pwm_neutral.copy()
    res = StepRun()
    st = {"pwm": float(neutral[cfg.channel]), "last_t": clock(), "last_rx": clock()}

    def command(p: float) -> None:
        vec = neutral.copy()
        vec[cfg.channel] = p
        st["pwm"] = float(output.command(vec)[cfg.channel])

    def pump(collect: list | None) -> None:
        new = new_readings(instruments, st, clock(), cfg.silence_s, StepAbort)
        for s in new:
            res.samples += 1
            if s.current_a > cfg.max_current_a:
                raise StepAbort(f"over-current: {s.current_a:.2f} A > {cfg.max_current_a:g} A at {st['pwm']:.0f} us")
            if not math.isfinite(s.thrust_n):
                raise StepAbort("the load cell is not scaled (raw counts and no counts_per_n): "
                                "run `liva-fsw calib thrusters loadcell` first and pass --loadcell")
            if collect is not None:
                collect.append(s)

    def hold(seconds: float, collect: list | None) -> None:
        end = clock() + seconds
        last_cmd = clock()
        while True:
            pump(collect)
            now = clock()
            if now >= end:
                return
            if now - last_cmd >= cfg.refresh_s:
                command(st["pwm"])
                last_cmd = now
            time.sleep(min(cfg.poll_s, end - now))

    def sent_time(p: float, t_before: float) -> float:
        """When the command ``p`` really went out: the driver's ``sent()`` stamp (a scheduled
        driver such as MAVLink sends on its own clock), else the time it was handed over."""
        deadline = clock() + 1.0
        while True:
            s = output.sent()
            if s is not None and abs(float(s.pwm_us[cfg.channel]) - p) < 0.5 and s.t >= t_before - 1e-9:
                return float(s.t)
            if clock() > deadline:
                return t_before
            time.sleep(cfg.poll_s)
            command(p)

    def check_output(p: float, when: str) -> None:
        """The board must be outputting what the step needs: a driver that lost its link holds
        neutral (and a fit of that would be nonsense)."""
        rep = output.output()
        if rep is not None and abs(float(rep[cfg.channel]) - p) > NEUTRAL_CONFIRM_US:
            raise StepAbort(f"the board reports {float(rep[cfg.channel]):g} us on channel {cfg.channel} {when} the step "
                            f"to {p:g} us (lost link? a driver that lost its link holds neutral); no fit")

    try:
        command(float(neutral[cfg.channel]))
        hold(cfg.pre_s, None)
        if cfg.tare_samples > 0:
            instruments.tare(cfg.tare_samples, timeout=max(5.0, 10 * cfg.silence_s))
            st["last_t"] = st["last_rx"] = clock()
        for k, (a, b) in enumerate(cfg.steps):
            if st["pwm"] != a:
                command(a)
                hold(cfg.pre_s, None)           # settle at the start: the model needs it steady
            win: list = []
            hold(cfg.baseline_s, win)
            check_output(a, "before")
            t0 = clock()
            command(b)
            t_cmd = sent_time(b, t0)
            hold(cfg.hold_s, win)
            check_output(b, "after")
            rec = StepRecord(a, b, t_cmd, np.array([s.t for s in win]), np.array([s.t_sensor for s in win]),
                             np.array([s.thrust_n for s in win]), np.array([s.current_a for s in win]))
            res.steps.append(rec)
            if raw_writer is not None:
                for s in win:
                    raw_writer.writerow([k, f"{a:.1f}", f"{b:.1f}", f"{t_cmd:.6f}", f"{s.t:.6f}", f"{s.t_sensor:.3f}",
                                         f"{s.thrust_n:.5f}", f"{s.current_a:.4f}"])
            if progress is not None:
                progress(k, len(cfg.steps), rec)
    except StepAbort as exc:
        res.aborted = str(exc)
    finally:
        res.neutral_confirmed = output.confirm_neutral(cfg.confirm_timeout_s, tol_us=NEUTRAL_CONFIRM_US,
                                                         poll_s=cfg.refresh_s)
        rep = output.output()
        res.final_output_us = [float(x) for x in (rep if rep is not None else output.last_commanded)]
    return res


def read_raw(path) -> list[StepRecord]:
    """The steps of a raw CSV written by ``run_steps`` (refit without the bench)."""
    rows: dict[int, list] = {}
    with open(path, newline="") as fh:
        rd = csv.DictReader(r for r in fh if not r.startswith("#"))
        missing = set(RAW_COLUMNS) - set(rd.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: not a step-response raw file (missing columns {sorted(missing)})")
        for i, r in enumerate(rd, start=2):
            try:
                rows.setdefault(int(r["step"]), []).append(
                    (float(r["from_us"]), float(r["to_us"]), float(r["t_cmd_s"]), float(r["t_s"]),
                     float(r["t_sensor_s"]), float(r["thrust_n"]), float(r["current_a"])))
            except (TypeError, ValueError):
                raise ValueError(f"{path}: row {i}: not a number") from None
    out = []
    for k in sorted(rows):
        a = np.array(rows[k])
        out.append(StepRecord(a[0, 0], a[0, 1], a[0, 2], a[:, 3], a[:, 4], a[:, 5], a[:, 6]))
    return out


# ---------------------------------------------------------------------------------------------
# the model and the fit

def _e_after(t, e0, e_end, tau, S):
    """Distance to go after time t (array) from e0 under de/dt = -min(e/tau, S), until e reaches
    e_end (then held); and the time it takes to get there."""
    tau = max(tau, 1e-6)
    knee = S * tau                       # above it the slew limit binds
    t = np.asarray(t, float)
    if e0 > knee:
        t_r = (e0 - knee) / S
        e = np.where(t < t_r, e0 - S * t, knee * np.exp(-(t - t_r) / tau))
    else:
        t_r = 0.0
        e = e0 * np.exp(-t / tau)
    if e_end <= 0:
        return e, math.inf
    if e_end >= e0:
        return np.full_like(t, e0), 0.0
    if e0 > knee and e_end >= knee:
        t_end = (e0 - e_end) / S
    elif e0 > knee:
        t_end = t_r + tau * math.log(knee / e_end)
    else:
        t_end = tau * math.log(e0 / e_end)
    return np.maximum(e, e_end), t_end


def step_kind(F0: float, F1: float, zero_n: float = 0.0) -> str:
    """"up" (|thrust| grows, one direction), "down" (falls, one direction) or "reversal" (through
    zero); a thrust within ``zero_n`` of zero counts as zero (a thruster at rest)."""
    a = 0.0 if abs(F0) <= zero_n else F0
    b = 0.0 if abs(F1) <= zero_n else F1
    if a * b < 0:
        return "reversal"
    return "up" if abs(b) > abs(a) else "down"


def response(t_rel, F0: float, F1: float, dead_s: float, tau_up: float, tau_down: float, slew: float,
             kind: str | None = None) -> np.ndarray:
    """The model's thrust at t_rel seconds after a command from F0 to F1 (F0 before, the dead time,
    then first order with the direction's time constant, rate-limited).  ``kind``: the step's
    direction (:func:`step_kind`; default: from the signs of F0 and F1)."""
    t_rel = np.asarray(t_rel, float)
    tt = np.maximum(t_rel - dead_s, 0.0)
    d = F1 - F0
    e0 = abs(d)
    sgn = 1.0 if d >= 0 else -1.0
    kind = kind or step_kind(F0, F1)
    if kind != "reversal":               # one direction all the way
        e, _ = _e_after(tt, e0, 0.0, tau_up if kind == "up" else tau_down, slew)
    else:                                # through zero: falls (spin-down) to 0, then grows (spin-up)
        e1, t_zero = _e_after(tt, e0, abs(F1), tau_down, slew)
        e2, _ = _e_after(np.maximum(tt - t_zero, 0.0), abs(F1), 0.0, tau_up, slew)
        e = np.where(tt < t_zero, e1, e2)
    return np.where(t_rel < dead_s, F0, F1 - sgn * e)


def sensor_to_host(t_host: np.ndarray, t_sensor: np.ndarray, stamp_resolution_s: float = 1e-3):
    """A map from the microcontroller's stamps to the host clock: the lower envelope of
    (reception - stamp) (the samples that arrived fastest), a line through the minimum of each of
    up to 10 chunks (clock drift), plus half the stamp resolution."""
    d = t_host - t_sensor
    n = len(d)
    k = max(1, min(10, n // 20))
    idx = np.array_split(np.argsort(t_sensor), k)
    xs = np.array([t_sensor[i[np.argmin(d[i])]] for i in idx if len(i)])
    ys = np.array([np.min(d[i]) for i in idx if len(i)])
    if len(xs) >= 2 and np.ptp(xs) > 0:
        b, a = np.polyfit(xs, ys, 1)
        # the line must stay under every sample (an envelope): lower it if it does not
        a -= max(0.0, float(np.max(a + b * t_sensor - d)))
    else:
        a, b = float(np.min(d)), 0.0
    return lambda ts: np.asarray(ts, float) + a + b * np.asarray(ts, float) + stamp_resolution_s / 2.0


@dataclass
class StepFit:
    dead_time_s: float
    spin_up_time_constant_s: float
    spin_down_time_constant_s: float
    slew_limit_n_per_s: float           # inf when no step was large enough to show one
    slew_identified: bool
    rms_n: float
    steps_used: int
    steps: list = field(default_factory=list)     # per step: from, to, F0, F1, direction, rms
    time_base: str = "sensor"
    notes: list = field(default_factory=list)

    def summary(self) -> dict:
        return {k: getattr(self, k) for k in ("dead_time_s", "spin_up_time_constant_s", "spin_down_time_constant_s",
                                              "slew_limit_n_per_s", "slew_identified", "rms_n", "steps_used",
                                              "time_base", "notes", "steps")}


def fit_steps(steps: list[StepRecord], *, time_base: str = "sensor", instrument_delay_s: float = 0.0,
              stamp_resolution_s: float = 1e-3, min_step_n: float | None = None) -> StepFit:
    """Fit dead time, time constants and slew limit to the recorded steps (module docstring)."""
    from scipy.optimize import least_squares
    if time_base not in ("sensor", "host"):
        raise ValueError(f"time_base must be 'sensor' or 'host', got {time_base!r}")
    if not steps:
        raise ValueError("no steps to fit")
    notes = []
    if time_base == "sensor":
        th = np.concatenate([s.t_host for s in steps])
        ts = np.concatenate([s.t_sensor for s in steps])
        if len(ts) < 10 or np.any(np.diff(ts) < -1e-9):
            notes.append("sensor stamps not increasing (a microcontroller reset?): host reception times used")
            time_base = "host"
        else:
            to_host = sensor_to_host(th, ts, stamp_resolution_s)
    data = []
    for s in steps:
        t = to_host(s.t_sensor) if time_base == "sensor" else s.t_host
        rel = t - s.t_cmd
        pre = s.thrust_n[rel < 0]
        post = s.thrust_n[rel > 0]
        if len(pre) < 3 or len(post) < 10:
            notes.append(f"step {s.from_us:g} -> {s.to_us:g} us: too few samples ({len(pre)} before, {len(post)} after)")
            continue
        F0 = float(np.mean(pre[-max(3, len(pre) // 2):]))
        F1 = float(np.mean(post[-max(5, len(post) // 4):]))
        noise = float(np.std(pre)) if len(pre) > 3 else 0.0
        data.append([s, rel, F0, F1, noise, None])
    if not data:
        raise ValueError("no step has enough samples to fit")
    noise = float(np.median([d[4] for d in data]))
    thresh = min_step_n if min_step_n is not None else max(10.0 * noise, 0.2)
    for d in data:
        d[5] = step_kind(d[2], d[3], zero_n=max(5.0 * noise, 0.05))
    used = [d for d in data if abs(d[3] - d[2]) >= thresh]
    for d in data:
        if d not in used:
            notes.append(f"step {d[0].from_us:g} -> {d[0].to_us:g} us: thrust changed only {d[3] - d[2]:+.3f} N "
                         f"(< {thresh:.3g} N): not used")
    if not used:
        raise ValueError("no step changed the thrust by more than the noise: is the thruster running, the load "
                         "cell scaled, the PWM outside the deadband?")
    ups = [d for d in used if d[5] == "up"]
    downs = [d for d in used if d[5] == "down"]
    if not ups:
        notes.append("no spin-up step: spin-up time constant not identified")
    if not downs:
        notes.append("no spin-down step: spin-down time constant not identified")

    # initial guesses from the 10 % and 63 % crossings of the largest step
    big = max(used, key=lambda d: abs(d[3] - d[2]))
    s, rel, F0, F1 = big[:4]
    frac = (s.thrust_n - F0) / (F1 - F0)
    after = rel > 0
    t10 = float(rel[after][np.argmax(frac[after] > 0.1)]) if np.any(frac[after] > 0.1) else 0.05
    t63 = float(rel[after][np.argmax(frac[after] > 0.632)]) if np.any(frac[after] > 0.632) else t10 + 0.1
    tau0 = max(t63 - t10, 0.01)
    td0 = max(t10 - 0.1 * tau0, 0.0)
    # the steepest slope seen (over 5 samples): where a slew limit would show
    slope = 10.0
    for d in used:
        y, x = d[0].thrust_n, d[1]
        if len(y) > 6:
            sl_ = np.abs(y[5:] - y[:-5]) / np.maximum(x[5:] - x[:-5], 1e-4)
            slope = max(slope, float(np.max(sl_)))
    p0 = [td0, math.log(tau0), math.log(tau0), math.log(slope)]
    for d in used:
        p0 += [d[2], d[3]]
    sig = max(noise, 1e-3)

    def resid(p):
        td, tu, tdn, sl = p[0], math.exp(p[1]), math.exp(p[2]), math.exp(p[3])
        out = []
        for i, (s, rel, _F0, _F1, _n, kind) in enumerate(used):
            out.append((response(rel, p[4 + 2 * i], p[5 + 2 * i], td, tu, tdn, sl, kind) - s.thrust_n) / sig)
        return np.concatenate(out)

    lo = [0.0, math.log(1e-3), math.log(1e-3), math.log(1.0)] + [-np.inf] * (2 * len(used))
    hi = [1.0, math.log(5.0), math.log(5.0), math.log(1e6)] + [np.inf] * (2 * len(used))
    p0 = np.clip(p0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
    best = None
    for td_try in (float(p0[0]), 0.5 * float(p0[0])):
        for sl_try in (slope, 3.0 * slope):
            q0 = p0.copy()
            q0[0] = min(max(td_try, 0.0), 1.0 - 1e-9)
            q0[3] = min(max(math.log(sl_try), lo[3] + 1e-9), hi[3] - 1e-9)
            r = least_squares(resid, q0, bounds=(lo, hi), x_scale="jac", max_nfev=4000)
            if best is None or r.cost < best.cost:
                best = r
    p = best.x
    td, tu, tdn, sl = p[0], math.exp(p[1]), math.exp(p[2]), math.exp(p[3])
    # is the slew limit seen?  only if it binds on some step: |dF| > S tau for that step's tau
    binds = any(abs(d[3] - d[2]) > 1.2 * sl * (tu if d[5] == "up" else tdn) for d in used)
    if not binds:
        notes.append(f"slew limit not binding on any step (fitted {sl:.3g} N/s is only a lower bound): "
                     "written as inf")
        sl_out = math.inf
    else:
        sl_out = float(sl)
    per, res_all = [], []
    for i, (s, rel, _F0, _F1, _n, kind) in enumerate(used):
        model = response(rel, p[4 + 2 * i], p[5 + 2 * i], td, tu, tdn, sl, kind)
        rr = model - s.thrust_n
        res_all.append(rr)
        per.append({"from_us": s.from_us, "to_us": s.to_us, "F0_n": round(float(p[4 + 2 * i]), 4),
                    "F1_n": round(float(p[5 + 2 * i]), 4), "rms_n": round(float(np.sqrt(np.mean(rr ** 2))), 4),
                    "kind": kind})
    rms = float(np.sqrt(np.mean(np.concatenate(res_all) ** 2)))
    return StepFit(max(0.0, float(td) - instrument_delay_s), float(tu) if ups else math.nan,
                   float(tdn) if downs else math.nan, sl_out, binds, rms, len(used), per, time_base, notes)


# ---------------------------------------------------------------------------------------------
# into the calibration file

def write_dynamics(path, fit: StepFit, thrusters: list[str], source: str, defaults=None) -> dict:
    """Put the fitted dynamics of ``thrusters`` into the calibration file at ``path`` (its tables
    and every other thruster's dynamics are kept; a time constant the steps could not identify keeps
    the file's previous value or the default).  The file is rewritten with tomli-w after its
    comment header, and loaded back through the vehicle's loader by the caller."""
    from pathlib import Path

    from liva_fsw.core.config import load_toml, toml_text
    from liva_fsw.core.thruster import default_dynamics
    p = Path(path)
    text = p.read_text()
    header_lines = []
    for ln in text.splitlines():
        if not ln.startswith("#"):
            break
        header_lines.append(ln[2:] if ln.startswith("# ") else ln[1:])
    header = "\n".join(header_lines)
    doc = load_toml(p)
    tables = doc.get("table", [])
    known = {n for t in tables for n in t.get("thrusters", [])}
    bad = [n for n in thrusters if n not in known]
    if bad:
        raise ValueError(f"{path}: no table for thruster(s) {bad} (tables: {sorted(known)})")
    dflt = defaults or default_dynamics()
    old = {}
    kept = []
    for d in doc.get("dynamics", []):
        rest = [n for n in d.get("thrusters", []) if n not in thrusters]
        for n in d.get("thrusters", []):
            old[n] = d
        if rest:
            kept.append(dict(d, thrusters=rest))
    prev = old.get(thrusters[0], {})

    def pick(key, val):
        if val is not None and math.isfinite(val):
            return round(float(val), 5)
        return float(prev.get(key, getattr(dflt, key)))
    entry = {"thrusters": list(thrusters), "dead_time_s": pick("dead_time_s", fit.dead_time_s),
             "spin_up_time_constant_s": pick("spin_up_time_constant_s", fit.spin_up_time_constant_s),
             "spin_down_time_constant_s": pick("spin_down_time_constant_s", fit.spin_down_time_constant_s),
             "slew_limit_n_per_s": (round(fit.slew_limit_n_per_s, 2) if math.isfinite(fit.slew_limit_n_per_s)
                                    else float("inf")),
             "measured": True, "source": source, "fit_rms_n": round(fit.rms_n, 4), "steps_used": fit.steps_used}
    doc["dynamics"] = kept + [entry]
    block = toml_text({"dynamics": doc["dynamics"]}, "Thruster dynamics: `liva-fsw calib thrusters step` "
                                                    "(docs/thrusters.md)")
    lines = text.splitlines(keepends=True)
    import re
    first = next((i for i, ln in enumerate(lines) if re.match(r"\s*\[\[dynamics\]\]", ln)), None)
    later_tables = first is not None and any(re.match(r"\s*\[(?!\[dynamics\]\])", ln) for ln in lines[first:])
    if first is None or not later_tables:
        # the dynamics sit at the end (as this tool writes them): keep the rest of the file as it is
        cut = len(lines) if first is None else first
        while cut > 0 and first is not None and lines[cut - 1].startswith("#"):
            cut -= 1
        body = "".join(lines[:cut]).rstrip("\n") + "\n\n" + block
    else:                                   # a hand-made file with tables after its dynamics: rewrite
        out = {k: v for k, v in doc.items() if k != "dynamics"}
        body = toml_text(out, header) + "\n" + block
    p.write_text(body)
    return entry
