"""``liva-fsw tune``: robust gains by CMA-ES over many seeds and model-parameter draws, on Dask.

The paper tunes K_P, K_I, K_D, alpha and beta by nonlinear programming (fmincon, §4) on one
simulation.  Gains tuned on one run fit that run's noise and current; this tuner minimises over a
set of *cases* at once:

* a case is (noise seed, model-parameter seed): the noise seed draws the current and the
  measurement noise, the parameter seed draws the scenario's model uncertainty
  (``liva_fsw.sim.scenarios.realise``'s ``param_seed``), so each simulated vehicle meets several
  noise realisations; default noise seeds 101-104 x parameter seeds 1001-1002 (8 cases), and
  results are reported on seeds 1-20 (``--report-seeds``): the two sets must not overlap;
* per run  J_run = sum_j IAE_j + w_e ISCI + w_c (S + L) (+ a penalty when the run diverged or its
  peak position error exceeds ``--max-error``), where S is the PWM's rail-to-rail swings per
  second and thruster (its total variation per second over the PWM range) and L the mean share of
  time a thruster sits at a rail (``liva_fsw.core.metrics.pwm_chatter``);
* per candidate  J = (1 - w_w) mean(J_run) + w_w max(J_run): the mean over the cases plus a share
  of the worst (``--worst-weight``);
* variables: log10 K_P, K_I, K_D per axis, alpha and beta on the feed-forward (2-DOF) axes, free
  in [-ff_bound, ff_bound] (the paper's PD feed-forward), and log10 of the estimator's position and
  attitude windows (``--no-windows`` keeps them); ``a`` stays as in the gains file (the paper sets
  it by trial and error).

Optimiser: CMA-ES (the ``cmaes`` package: small, numpy-only, the one Optuna uses), because it
parallelises by construction: a generation is lambda independent candidates x the cases, every run
a separate Dask task, so 2 cores or a 100-worker cluster are kept busy; SLSQP's finite differences
need n + 1 runs per case and then a sequential line search, and their gradients of this objective
(divergence penalties, saturation, chatter, seed noise) are unreliable.  CMA-ES also needs no
gradient scaling and is invariant to how the variables are scaled.

``--method pattern``: a parallel compass / pattern search (:class:`PatternSearch`) on the same
variables, bounds and unit steps, for refining a start that is already good (where CMA-ES's
population is mostly worse than its mean): each iteration polls the 2n points z +- h e_i as one
batch of tasks, moves to the best lower one (then one extrapolated step), otherwise halves h.

Engine: ``liva_fsw.app.engine`` (Dask distributed): an embedded LocalCluster with one worker
process per core by default, ``--scheduler ADDRESS`` for a cluster started with ``dask scheduler``
and ``dask worker``.  Progress lines go to stderr; ``--checkpoint FILE`` saves the optimiser's
history after every generation (and finished runs of the one in progress); ``--resume`` replays
it (the seeded optimiser asks the same candidates again: they are checked) and carries on.

The gains file records the exact command in ``source`` (TOML written with tomli-w).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from liva_fsw.app.cli.ranges import bounded
from liva_fsw.core.constants import DOF_NAMES, KINDS, REFERENCES, SCENARIOS

DEFAULT_SEEDS = "101-104"
DEFAULT_PARAM_SEEDS = "1001-1002"
DEFAULT_REPORT_SEEDS = "1-20"
GAIN_STEP = 0.25          # CMA-ES unit step of a log10 gain (a factor 1.8)
WINDOW_STEP = 0.15        # ... of a log10 window
FF_STEP = 0.03            # ... of alpha and beta
WINDOW_BOUNDS_S = (0.02, 1.0)
FILTER_BOUNDS_S = (1e-3, 0.5)   # the command filter's time constant (1 ms: one tick, i.e. off)
FILTER_START_S = 0.02    # where a filter that is off in the starting gains starts
FILTER_STEP = 0.2        # CMA-ES unit step of a log10 filter time constant
PREDICT_BOUNDS_S = (0.0, 0.3)   # the dead-time predictor's horizon (controllers: predict_s)
PREDICT_START_S = 0.11          # the start when the file has none: the thrusters' dead time
PREDICT_STEP = 0.03
A_STEP = 0.1             # ... of a log10 ultra-local a (--tune-a)
MIN_STEP = 1.0 / 16.0    # the pattern search stops when its poll step falls below this (unit steps)
CHECKPOINT_VERSION = 1
CHECKPOINT_FLUSH_S = 15.0   # finished runs of the generation / iteration in progress are saved this often


def register(sub) -> None:
    p = sub.add_parser("tune", help="robust gains: CMA-ES or a pattern search over seeds and model draws on a Dask cluster")
    p.add_argument("--scenario", default="tracking", help=" | ".join(SCENARIOS) + " | a .toml path")
    p.add_argument("--controller", default="hybrid", choices=KINDS)
    p.add_argument("--gains", default=None, help="starting gains file (default: the shipped one)")
    p.add_argument("--start-from", default=None, metavar="FILE",
                   help="start from another controller's gains file (K_P, K_I, K_D, a, estimator settings)")
    p.add_argument("--seeds", default=DEFAULT_SEEDS, help=f"noise seeds to tune on (default {DEFAULT_SEEDS})")
    p.add_argument("--param-seeds", default=DEFAULT_PARAM_SEEDS,
                   help=f"model-parameter draws (seeds of the scenario's uncertainty; default {DEFAULT_PARAM_SEEDS}; "
                        "one draw is used when the scenario has no uncertainty)")
    p.add_argument("--uncertainty", type=bounded("--uncertainty", 0.0, 1.0), default=None, metavar="FRACTION",
                   help="model uncertainty of the tuning runs (default: the scenario's; the report seeds fly the "
                        "scenario as it is)")
    p.add_argument("--report-seeds", default=DEFAULT_REPORT_SEEDS,
                   help=f"seeds results are reported on (default {DEFAULT_REPORT_SEEDS}): must not overlap --seeds; "
                        "the tuned gains are flown on them at the end")
    p.add_argument("--no-report", action="store_true", help="do not fly the report seeds at the end")
    p.add_argument("--trajectory", choices=REFERENCES, default=None, help="fly this reference instead of the scenario's")
    p.add_argument("--duration", type=bounded("--duration", 0.0, 86400.0, lo_open=True, unit="s"), default=None, help="simulated seconds per run (default: scenario's)")
    p.add_argument("--generations", "--maxiter", dest="generations", type=bounded("--generations", 1, 100000, integer=True), default=20,
                   help="CMA-ES generations, or pattern-search iterations (default 20)")
    p.add_argument("--popsize", type=bounded("--popsize", 2, 10000, integer=True), default=None, help="candidates per generation (default 4 + 3 ln n)")
    p.add_argument("--method", choices=("cma", "pattern"), default="cma",
                   help="cma: CMA-ES (default); pattern: a parallel compass / pattern search (Kolda, Lewis & "
                        "Torczon 2003): each iteration polls z +- h e_i on every variable at once, moves to the best "
                        "poll point that lowers J, otherwise halves h (docs/control.md)")
    p.add_argument("--sigma0", type=bounded("--sigma0", 0.0, 100.0, lo_open=True), default=1.0,
                   help=f"initial step in units of {GAIN_STEP:g} decade per gain, {FF_STEP:g} per alpha/beta (default 1); "
                        "for --method pattern the starting poll step h (1 is a good start)")
    p.add_argument("--min-step", type=bounded("--min-step", 0.0, 100.0, lo_open=True), default=None,
                   help=f"--method pattern: stop when the poll step h falls below this (unit steps; default {MIN_STEP:g})")
    p.add_argument("--no-extrapolate", action="store_true",
                   help="--method pattern: after an accepted poll point, do not try one more step in its direction")
    p.add_argument("--span", type=bounded("--span", 0.0, 10.0, lo_open=True), default=0.7, help="log10 bounds of each gain around the start (default 0.7)")
    p.add_argument("--ff-bound", type=bounded("--ff-bound", 0.0, 10.0, lo_open=True), default=0.3, help="bound of |alpha|, |beta| (default 0.3)")
    p.add_argument("--no-windows", action="store_true", help="keep the estimator windows of the starting gains")
    p.add_argument("--no-filter", action="store_true",
                   help="keep the command filters of the starting gains (default: tune one time constant for x, y, z "
                        "and one for phi, theta, psi)")
    p.add_argument("--freeze", default="", metavar="AXES",
                   help="comma-separated axes whose gains stay as in the starting file (e.g. theta: the shipped vehicle "
                        "leaves pitch to its restoring moment, so its gains change nothing)")
    p.add_argument("--predict", action="store_true",
                   help="also tune the dead-time predictor's horizon predict_s (one for x, y, z, one for phi, "
                        "theta, psi; 0-0.3 s): for scenarios whose thrusters lag (vehicle-*)")
    p.add_argument("--tune-a", action="store_true", help="also tune the ultra-local a of each i-PID axis (log10, +-0.5 decade)")
    p.add_argument("--effort-weight", type=bounded("--effort-weight", 0.0, 1e6), default=0.02, help="weight of ISCI (default 0.02)")
    p.add_argument("--chatter-weight", type=bounded("--chatter-weight", 0.0, 1e6), default=0.5,
                   help="weight of the chatter figure (rail-to-rail swings per second + share at a rail; default 0.5)")
    p.add_argument("--worst-weight", type=bounded("--worst-weight", 0.0, 1.0), default=0.3, help="share of the worst case in J (default 0.3)")
    p.add_argument("--max-error", type=bounded("--max-error", 0.0, 1000.0, lo_open=True, unit="m"), default=2.0, help="penalise a peak position error above this [m]")
    p.add_argument("--max-seconds", type=bounded("--max-seconds", 0.0, 1e7, lo_open=True, unit="s"), default=3600.0, help="stop after this wall time (default 3600)")
    p.add_argument("--cma-seed", type=bounded("--cma-seed", 0, 2**32 - 1, integer=True), default=None,
                   help="CMA-ES's own seed (default 0; the pattern search draws nothing)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="Dask scheduler (tcp://host:8786 or a scheduler file); default: an embedded local cluster")
    p.add_argument("--workers", type=bounded("--workers", 1, 256, integer=True), default=None, help="worker processes of the embedded cluster (default 2)")
    p.add_argument("--checkpoint", metavar="FILE", default=None, help="save progress here after every generation")
    p.add_argument("--resume", action="store_true", help="carry on from --checkpoint")
    p.add_argument("--summary", metavar="FILE", default=None, help="also write the run's figures as JSON")
    p.add_argument("--quiet", action="store_true", help="fewer progress lines")
    p.add_argument("-o", "--out", required=True, help="gains file to write")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------
# the decision variables

def layout_for(kind: str, windows: bool = True, filters: bool = False, tune_a: bool = False,
               freeze=(), predict: bool = False) -> list[tuple[str, str]]:
    from liva_fsw.core.controllers import modes_for
    modes = modes_for(kind)
    lay = []
    for j, ax in enumerate(DOF_NAMES):
        if ax in freeze:
            continue
        lay += [(ax, "K_P"), (ax, "K_I"), (ax, "K_D")]
        if modes[j] == 2:
            lay += [(ax, "alpha"), (ax, "beta")]
        if tune_a and modes[j] >= 1:
            lay += [(ax, "a")]
    if windows:
        lay += [("estimator", "window_position_s"), ("estimator", "window_attitude_s")]
    if filters:
        lay += [("filter", "position"), ("filter", "attitude")]    # filter_s of x, y, z / phi, theta, psi
    if predict and kind != "pid":
        lay += [("predict", "position"), ("predict", "attitude")]  # predict_s of x, y, z / phi, theta, psi
    return lay


FILTER_AXES = {"position": ("x", "y", "z"), "attitude": ("phi", "theta", "psi")}


def _is_log(key: str) -> bool:
    return key in ("K_P", "K_I", "K_D", "a", "window_position_s", "window_attitude_s")


def space(base, layout, span: float, ff_bound: float):
    """(x0, lo, hi, step) in the variables' own coordinates (log10 for gains and windows)."""
    from liva_fsw.core.controllers import GAIN_LIMITS
    x0, lo, hi, step = [], [], [], []
    for ax, key in layout:
        if ax == "predict":
            v = max(base.get(a, "predict_s") for a in FILTER_AXES[key])
            x0.append(float(np.clip(v if v > 0 else PREDICT_START_S, *PREDICT_BOUNDS_S)))
            lo.append(PREDICT_BOUNDS_S[0])
            hi.append(PREDICT_BOUNDS_S[1])
            step.append(PREDICT_STEP)
        elif ax == "filter":
            v = max(base.get(a, "filter_s") for a in FILTER_AXES[key])
            lv = math.log10(min(max(v if v > 0 else FILTER_START_S, FILTER_BOUNDS_S[0]), FILTER_BOUNDS_S[1]))
            x0.append(lv)
            lo.append(math.log10(FILTER_BOUNDS_S[0]))
            hi.append(math.log10(FILTER_BOUNDS_S[1]))
            step.append(FILTER_STEP)
        elif key == "a":
            lv = math.log10(base.get(ax, key))
            x0.append(lv)
            lo.append(lv - 0.5)
            hi.append(lv + 0.5)
            step.append(A_STEP)
        elif ax == "estimator":
            v = getattr(base, key)
            lv = math.log10(min(max(v, WINDOW_BOUNDS_S[0]), WINDOW_BOUNDS_S[1]))
            x0.append(lv)
            lo.append(math.log10(WINDOW_BOUNDS_S[0]))
            hi.append(math.log10(WINDOW_BOUNDS_S[1]))
            step.append(WINDOW_STEP)
        elif _is_log(key):
            lv = math.log10(max(base.get(ax, key), 1e-4))
            x0.append(lv)
            lo.append(max(lv - span, -4.0))
            hi.append(min(lv + span, math.log10(GAIN_LIMITS[key][1])))
            step.append(GAIN_STEP)
        else:
            x0.append(float(np.clip(base.get(ax, key), -ff_bound, ff_bound)))
            lo.append(-ff_bound)
            hi.append(ff_bound)
            step.append(FF_STEP)
    return np.array(x0), np.array(lo), np.array(hi), np.array(step)


def apply_x(base, x, layout):
    """The gains of the variables ``x`` (clipped to the gains' limits)."""
    from liva_fsw.core.controllers import GAIN_LIMITS, Gains
    g = Gains(base.kind, base.G.copy(), base.window_position_s, base.window_attitude_s,
              base.use_current_feedforward, base.integral_limit, base.source)
    for val, (ax, key) in zip(np.asarray(x, float), layout):
        if ax == "predict":
            for a in FILTER_AXES[key]:
                g.set(a, predict_s=float(np.clip(val, *PREDICT_BOUNDS_S)))
        elif ax == "filter":
            for a in FILTER_AXES[key]:
                g.set(a, filter_s=float(np.clip(10.0 ** val, *FILTER_BOUNDS_S)))
        elif ax == "estimator":
            setattr(g, key, float(np.clip(10.0 ** val, *WINDOW_BOUNDS_S)))
        elif _is_log(key):
            g.set(ax, **{key: float(np.clip(10.0 ** val, *GAIN_LIMITS[key]))})
        else:
            g.set(ax, **{key: float(np.clip(val, *GAIN_LIMITS[key]))})
    return g


# ---------------------------------------------------------------------------------------------
# the objective

def run_objective(res: dict, w: dict) -> float:
    """J_run of one run's figures (``liva_fsw.app.engine.run_case``)."""
    total = float(res.get("duration_s") or 0.0) or 1.0
    if res.get("status") != "ok" or "iae" not in res:
        frac_left = 1.0 - min(1.0, float(res.get("simulated_s") or 0.0) / total)
        return 1e3 * (1.0 + frac_left)
    c = res.get("chatter") or {}
    chatter = float(c.get("full_swings_per_s", 0.0)) + float(c.get("at_limit_share_mean", 0.0))
    J = sum(res["iae"].values()) + w["effort"] * res["isci"] + w["chatter"] * chatter
    peak = float(res.get("peak_position_error_m", 0.0))
    if peak > w["max_error"]:
        J += 100.0 * (peak - w["max_error"])
    return float(J)


def aggregate(js, worst_weight: float) -> float:
    js = np.asarray(js, float)
    return float((1.0 - worst_weight) * np.mean(js) + worst_weight * np.max(js))


# ---------------------------------------------------------------------------------------------
# the pattern search (the optimiser alone: points in, J values back; no objective inside)

class PatternSearch:
    """A parallel compass search (a generalised pattern search with the 2n coordinate directions;
    Torczon 1997, Kolda, Lewis & Torczon 2003, "Optimization by direct search", SIAM Review 45) in
    the tuner's z-space (unit steps, box ``[zlo, zhi]``), started at z = 0 whose J is ``J0``.

    Each iteration: :meth:`ask` gives the poll points z +- h e_i (clipped to the box; a point equal
    to the centre is left out), all to be evaluated at once; :meth:`tell` with their J moves the
    centre to the best one if it is lower than the centre's J, otherwise halves h.  After a move,
    and with ``extrapolate``, the next :meth:`ask` is one extrapolated point (the new centre plus
    the accepted step again, clipped), taken if it is lower still; then the next poll.  The centre's
    J only ever goes down, so the result is never worse than the start.  ``converged`` once
    h < ``min_step``.
    """

    def __init__(self, zlo, zhi, h0: float, min_step: float, J0: float, extrapolate: bool = True):
        self.zlo, self.zhi = np.asarray(zlo, float), np.asarray(zhi, float)
        if self.zlo.shape != self.zhi.shape or np.any(self.zlo > 0) or np.any(self.zhi < 0):
            raise ValueError("pattern search: the box [zlo, zhi] must hold the start z = 0")
        if not (h0 > 0 and min_step > 0 and math.isfinite(h0) and math.isfinite(min_step)):
            raise ValueError(f"pattern search: steps must be positive (h0 {h0!r}, min_step {min_step!r})")
        self.z = np.zeros(self.zlo.size)
        self.J = float(J0)
        self.h = float(h0)
        self.min_step = float(min_step)
        self.extrapolate = bool(extrapolate)
        self.phase = "poll"
        self._asked = None
        self._step = None              # the accepted step (for the extrapolation)

    @property
    def converged(self) -> bool:
        return self.h < self.min_step

    def ask(self) -> tuple[list[np.ndarray], list[str]]:
        """The points to evaluate now and their labels ("+3", "-0": direction and variable index;
        "extrapolate")."""
        if self.phase == "extra":
            pts, labels = [np.clip(self.z + self._step, self.zlo, self.zhi)], ["extrapolate"]
        else:
            pts, labels = [], []
            for i in range(self.z.size):
                for sign in (+1, -1):
                    p = self.z.copy()
                    p[i] = np.clip(p[i] + sign * self.h, self.zlo[i], self.zhi[i])
                    if p[i] != self.z[i]:
                        pts.append(p)
                        labels.append(f"{'+' if sign > 0 else '-'}{i}")
        self._asked = (pts, labels)
        return pts, labels

    def tell(self, Js) -> dict:
        """J of the points :meth:`ask` gave; returns what happened: ``accepted`` (the label or None),
        ``J`` (the centre's J now), ``h`` (the step now), ``phase`` (what the next ask gives)."""
        if self._asked is None:
            raise RuntimeError("pattern search: tell() without ask()")
        pts, labels = self._asked
        self._asked = None
        Js = [float(j) for j in Js]
        if len(Js) != len(pts):
            raise ValueError(f"pattern search: {len(Js)} values for {len(pts)} points")
        ib = int(np.argmin(Js)) if Js else -1
        accepted = None
        if ib >= 0 and math.isfinite(Js[ib]) and Js[ib] < self.J:
            accepted = labels[ib]
            self._step = pts[ib] - self.z
            self.z, self.J = pts[ib].copy(), Js[ib]
        if self.phase == "extra":
            self.phase = "poll"
        elif accepted is not None:
            nxt = np.clip(self.z + self._step, self.zlo, self.zhi)
            self.phase = "extra" if self.extrapolate and np.any(nxt != self.z) else "poll"
        else:
            self.h *= 0.5
        return {"accepted": accepted, "J": self.J, "h": self.h, "phase": self.phase}


def pattern_minimise(f, zlo, zhi, h0: float = 1.0, min_step: float = MIN_STEP, max_iter: int = 100,
                     extrapolate: bool = True):
    """The pattern search on a batch objective ``f(list of z) -> list of J`` (the tuner runs the same
    steps on the Dask engine); returns (z, J, iterations)."""
    J0, = f([np.zeros(len(zlo))])
    ps = PatternSearch(zlo, zhi, h0, min_step, J0, extrapolate)
    it = 0
    while it < max_iter and not ps.converged:
        pts, _ = ps.ask()
        ps.tell(f(pts) if pts else [])
        if ps.phase == "extra":
            pts, _ = ps.ask()
            ps.tell(f(pts))
        it += 1
    return ps.z, ps.J, it


# ---------------------------------------------------------------------------------------------
# checkpoint

def _sha(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def save_checkpoint(path: str, state: dict) -> None:
    """Atomically (a crash mid-write leaves the previous checkpoint)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(state, fh, indent=1)
    os.replace(tmp, path)


def load_checkpoint(path: str, config: dict) -> dict:
    try:
        st = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"--resume: cannot read the checkpoint {path}: {exc}") from None
    if st.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"--resume: {path} is checkpoint version {st.get('version')!r}, this tuner writes "
                         f"{CHECKPOINT_VERSION}")
    old = st.get("config", {})
    old.setdefault("method", "cma")             # checkpoints from before --method were CMA-ES's
    if old["method"] != config.get("method"):
        raise ValueError(f"--resume: {path} was written by --method {old['method']}, this run is --method "
                         f"{config.get('method')}; resume with the same method (or start a new checkpoint)")
    for k in sorted(set(old) | set(config)):
        if k in ("generations", "max_seconds", "report_seeds", "out", "scheduler", "workers"):
            continue                 # may change between runs
        if old.get(k) != config.get(k):
            raise ValueError(f"--resume: {path} was written for {k} = {old.get(k)!r}, this run has {config.get(k)!r}; "
                             "resume with the same options (or start a new checkpoint)")
    return st


# ---------------------------------------------------------------------------------------------


def _command(args, seeds, pseeds) -> str:
    from liva_fsw.app.engine import format_seeds
    parts = ["liva-fsw", "tune", "--scenario", args.scenario, "--controller", args.controller]
    if args.gains:
        parts += ["--gains", args.gains]
    if args.start_from:
        parts += ["--start-from", args.start_from]
    parts += ["--seeds", format_seeds(seeds), "--param-seeds", format_seeds(pseeds) if pseeds != [None] else "none"]
    if args.uncertainty is not None:
        parts += ["--uncertainty", f"{args.uncertainty:g}"]
    if args.trajectory:
        parts += ["--trajectory", args.trajectory]
    if args.duration:
        parts += ["--duration", f"{args.duration:g}"]
    if args.method != "cma":
        parts += ["--method", args.method]
    parts += ["--generations", str(args.generations)]
    if args.popsize:
        parts += ["--popsize", str(args.popsize)]
    if args.method == "pattern":
        parts += ["--min-step", f"{_min_step(args):g}"]
        if args.no_extrapolate:
            parts.append("--no-extrapolate")
    parts += ["--sigma0", f"{args.sigma0:g}", "--span", f"{args.span:g}", "--ff-bound", f"{args.ff_bound:g}"]
    if args.no_windows:
        parts.append("--no-windows")
    if args.no_filter:
        parts.append("--no-filter")
    if args.tune_a:
        parts.append("--tune-a")
    if args.predict:
        parts.append("--predict")
    if args.freeze:
        parts += ["--freeze", args.freeze]
    parts += ["--effort-weight", f"{args.effort_weight:g}", "--chatter-weight", f"{args.chatter_weight:g}",
              "--worst-weight", f"{args.worst_weight:g}", "--max-error", f"{args.max_error:g}",
              "--max-seconds", f"{args.max_seconds:g}"]
    if args.method == "cma":
        parts += ["--cma-seed", str(args.cma_seed or 0)]
    if args.report_seeds != DEFAULT_REPORT_SEEDS:
        parts += ["--report-seeds", args.report_seeds]
    if args.no_report:
        parts.append("--no-report")
    parts += ["-o", args.out]
    return shlex.join(parts)


def _min_step(args) -> float:
    return MIN_STEP if args.min_step is None else args.min_step


def _check_method_flags(args) -> None:
    """Each optimiser's own flags, refused with the other one (a flag that would do nothing)."""
    if args.method == "pattern":
        for flag, val in (("--popsize", args.popsize), ("--cma-seed", args.cma_seed)):
            if val is not None:
                raise ValueError(f"{flag} is a CMA-ES setting: it does nothing with --method pattern")
        h_min = _min_step(args)
        if not (math.isfinite(h_min) and h_min > 0):
            raise ValueError(f"--min-step = {h_min!r}: a positive number of unit steps")
        if h_min > args.sigma0:
            raise ValueError(f"--min-step {h_min:g} is above --sigma0 {args.sigma0:g} (the starting poll step): "
                             "the search would stop before its first poll")
    else:
        for flag, val in (("--min-step", args.min_step), ("--no-extrapolate", args.no_extrapolate or None)):
            if val is not None:
                raise ValueError(f"{flag} is a pattern-search setting: use it with --method pattern")


def _base_gains(args, scenario_name: str):
    from liva_fsw.core.config import load_toml
    from liva_fsw.core.controllers import ROW, gains_scenario, load_gains
    base = load_gains(args.controller, args.gains, scenario=gains_scenario(scenario_name))
    if args.start_from:
        other = load_gains(load_toml(args.start_from).get("controller", ""), args.start_from)
        for key in ("K_P", "K_I", "K_D", "a", "filter_s", "predict_s"):
            base.G[ROW[key]] = other.G[ROW[key]]
        base.window_position_s, base.window_attitude_s = other.window_position_s, other.window_attitude_s
        base.use_current_feedforward = other.use_current_feedforward
        base.integral_limit = other.integral_limit
    return base


def run(args) -> int:
    try:
        return _run(args)
    except ValueError as exc:
        print(f"liva-fsw tune: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    from liva_fsw.app import engine
    from liva_fsw.sim.scenarios import load_scenario

    seeds = engine.parse_seeds(args.seeds, "--seeds")
    report_seeds = engine.parse_seeds(args.report_seeds, "--report-seeds")
    engine.check_disjoint(seeds, report_seeds)
    sname, stext = engine.scenario_text(args.scenario)
    sc = load_scenario(args.scenario)
    unc = sc.uncertainty if args.uncertainty is None else args.uncertainty
    if not 0.0 <= unc <= 0.9:
        raise ValueError(f"--uncertainty {unc:g}: a fraction in [0, 0.9]")
    if unc > 0 and args.param_seeds.strip().lower() != "none":
        pseeds: list = engine.parse_seeds(args.param_seeds, "--param-seeds")
    else:
        pseeds = [None]
    if args.resume and not args.checkpoint:
        raise ValueError("--resume needs --checkpoint FILE")
    for name in ("effort_weight", "chatter_weight", "max_error", "sigma0", "span", "ff_bound"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0) or (name in ("sigma0", "span", "ff_bound") and v == 0):
            raise ValueError(f"--{name.replace('_', '-')} = {v!r}: a positive number")
    if not 0.0 <= args.worst_weight <= 1.0:
        raise ValueError(f"--worst-weight = {args.worst_weight!r}: a share in [0, 1]")
    _check_method_flags(args)
    pattern = args.method == "pattern"
    cases = [(s, p) for p in pseeds for s in seeds]
    base = _base_gains(args, sname)
    freeze = [a.strip() for a in args.freeze.split(",") if a.strip()]
    for a in freeze:
        if a not in DOF_NAMES:
            raise ValueError(f"--freeze {a!r}: not an axis (one of {', '.join(DOF_NAMES)})")
    layout = layout_for(args.controller, windows=not args.no_windows, filters=not args.no_filter,
                        tune_a=args.tune_a, freeze=freeze, predict=args.predict)
    x0, lo, hi, step = space(base, layout, args.span, args.ff_bound)
    n = len(x0)
    popsize = None if pattern else (args.popsize or (4 + int(3 * math.log(n))))
    if popsize is not None and popsize < 4:
        raise ValueError(f"--popsize {popsize}: at least 4 (CMA-ES recombines the best half)")
    weights = {"effort": args.effort_weight, "chatter": args.chatter_weight, "max_error": args.max_error}
    command = _command(args, seeds, pseeds)
    config = {"scenario": sname, "scenario_sha": _sha(stext), "controller": args.controller,
              "start_gains_sha": _sha(base.to_toml()), "cases": cases, "layout": layout,
              "x0": x0.tolist(), "lo": lo.tolist(), "hi": hi.tolist(), "step": step.tolist(), "popsize": popsize,
              "sigma0": args.sigma0, "cma_seed": args.cma_seed or 0, "weights": weights, "worst_weight": args.worst_weight,
              "duration_s": args.duration, "reference": args.trajectory, "uncertainty": args.uncertainty,
              "method": args.method}
    if pattern:
        del config["popsize"], config["cma_seed"]
        config.update(min_step=_min_step(args), extrapolate=not args.no_extrapolate)
    config = json.loads(json.dumps(config))         # the form a checkpoint holds (lists, not tuples)
    zlo, zhi = (lo - x0) / step, (hi - x0) / step
    if not pattern:
        from cmaes import CMA
        cma = CMA(mean=np.zeros(n), sigma=args.sigma0, bounds=np.stack([zlo, zhi], axis=1), seed=args.cma_seed or 0,
                  population_size=popsize)

    def x_of(z):
        return x0 + np.asarray(z, float) * step

    def specs_for(x, tag):
        gt = apply_x(base, x, layout).to_toml()
        return [engine.run_spec(scenario=(sname, stext), controller=args.controller, gains_toml=gt, seed=s,
                                param_seed=p, duration_s=args.duration, reference=args.trajectory,
                                uncertainty=args.uncertainty, tag=[tag, k]) for k, (s, p) in enumerate(cases)]

    state = {"version": CHECKPOINT_VERSION, "config": config, "command": command, "start": None,
             "generations": [], "pending": {}, "best": None, "runs": 0, "simulated_s": 0.0, "wall_s": 0.0,
             "workers": {}}
    if pattern:
        state["iterations"] = []
    if args.resume:
        state = load_checkpoint(args.checkpoint, config)
    if args.resume and pattern:
        state.setdefault("iterations", [])
    elif args.resume:
        for gi, gen in enumerate(state["generations"]):
            zs = [cma.ask() for _ in range(popsize)]
            if not np.allclose(np.array(zs), np.array(gen["z"]), rtol=0, atol=1e-9):
                raise ValueError(f"--resume: the optimiser asked other candidates than the checkpoint holds at "
                                 f"generation {gi} (another cmaes version?); start a new checkpoint")
            cma.tell(list(zip(zs, gen["J"])))
    if args.resume:
        print(f"tune: resumed {args.checkpoint}: {len(state.get('iterations', state['generations']))} "
              f"{'iterations' if pattern else 'generations'}, best J "
              f"{state['best']['J'] if state['best'] else float('nan'):.5g}, {state['runs']} runs", file=sys.stderr)
    wall0 = time.perf_counter() - float(state.get("wall_s", 0.0))
    last_flush = [time.perf_counter()]

    def checkpoint(force=False):
        state["wall_s"] = time.perf_counter() - wall0
        if args.checkpoint and (force or time.perf_counter() - last_flush[0] > CHECKPOINT_FLUSH_S):
            save_checkpoint(args.checkpoint, state)
            last_flush[0] = time.perf_counter()

    def evaluate(client, xs, gkey):
        """J of every candidate x (all cases of all candidates in flight at once)."""
        specs, owner = [], []
        for i, x in enumerate(xs):
            for sp in specs_for(x, f"{gkey}:{i}"):
                k = f"{gkey}:{i}:{sp['tag'][1]}"
                if k not in state["pending"]:
                    specs.append(sp)
                    owner.append(k)

        def on_result(j, res):
            state["pending"][owner[j]] = {key: res.get(key) for key in
                                          ("status", "iae", "isci", "ivci", "chatter", "peak_position_error_m",
                                           "simulated_s", "duration_s", "seed", "param_seed", "worker")}
            state["runs"] += 1
            state["simulated_s"] += float(res.get("simulated_s") or 0.0)
            wk = res.get("worker") or "?"
            state["workers"][wk] = state["workers"].get(wk, 0) + 1
            checkpoint()

        def progress(done, total, el):
            if not args.quiet:
                print(f"    {gkey}: {done}/{total} runs, {el:.0f} s", file=sys.stderr, flush=True)

        engine.run_many(client, specs, on_result=on_result, progress=progress, progress_every_s=20.0)
        Js, per = [], []
        for i in range(len(xs)):
            rs = [state["pending"][f"{gkey}:{i}:{k}"] for k in range(len(cases))]
            jr = [run_objective(r, weights) for r in rs]
            Js.append(aggregate(jr, args.worst_weight))
            per.append(rs)
        return Js, per

    t_gen = time.perf_counter()
    with engine.cluster(args.scheduler, args.workers, quiet=args.quiet) as client:
        if state["start"] is None:
            (J0,), per0 = evaluate(client, [x0], "start")
            state["start"] = {"J": J0, "failed": sum(r["status"] != "ok" for r in per0[0])}
            state["best"] = {"J": J0, "x": x0.tolist(), "generation": -1}
            state["pending"] = {}
            checkpoint(force=True)
        print(f"tune {args.controller} on {sname}: {n} variables, {len(cases)} cases (seeds {engine.format_seeds(seeds)}"
              + (f" x parameter draws {engine.format_seeds(pseeds)}" if pseeds != [None] else
                 (f", {unc:g} model uncertainty drawn by each noise seed" if unc > 0 else ", no model uncertainty"))
              + (f"), pattern search from step {args.sigma0:g} to {_min_step(args):g}" if pattern else
                 f"), population {popsize}") + f"; start J = {state['start']['J']:.5g}", file=sys.stderr, flush=True)
        stopped = ""
        if pattern:
            stopped = _pattern_loop(args, state, evaluate, client, x_of, layout, zlo, zhi, len(cases), checkpoint,
                                    wall0)
        while not pattern and len(state["generations"]) < args.generations:
            if time.perf_counter() - wall0 > args.max_seconds:
                stopped = "--max-seconds reached"
                break
            g = len(state["generations"])
            zs = [cma.ask() for _ in range(popsize)]
            xs = [x_of(z) for z in zs]
            Js, per = evaluate(client, xs, f"g{g}")
            cma.tell(list(zip(zs, Js)))
            ib = int(np.argmin(Js))
            failed = sum(r["status"] != "ok" for rs in per for r in rs)
            state["generations"].append({"z": [np.asarray(z).tolist() for z in zs], "J": [float(j) for j in Js],
                                         "failed_runs": failed})
            if Js[ib] < state["best"]["J"]:
                state["best"] = {"J": float(Js[ib]), "x": xs[ib].tolist(), "generation": g}
            state["pending"] = {}
            checkpoint(force=True)
            el = time.perf_counter() - wall0
            dt = time.perf_counter() - t_gen
            t_gen = time.perf_counter()
            print(f"  generation {g + 1:3d}/{args.generations}: best J {state['best']['J']:.5g} "
                  f"(this generation {min(Js):.5g} .. median {np.median(Js):.5g}; {failed} of {len(Js) * len(cases)} "
                  f"runs failed), {dt:.0f} s; {state['runs']} runs, {state['simulated_s'] / max(el, 1e-9):.3g} "
                  f"simulated s per wall s", file=sys.stderr, flush=True)
            if cma.should_stop():
                stopped = "CMA-ES converged (step below tolerance)"
                break
        if stopped:
            print(f"  stopped: {stopped}", file=sys.stderr)
        best_g = apply_x(base, np.array(state["best"]["x"]), layout)
        report = None
        if not args.no_report:
            gt = best_g.to_toml()
            specs = [engine.run_spec(scenario=(sname, stext), controller=args.controller, gains_toml=gt, seed=s,
                                     duration_s=args.duration, reference=args.trajectory, tag=["report", s])
                     for s in report_seeds]
            rs = engine.run_many(client, specs)
            ok = [r for r in rs if r.get("status") == "ok"]
            siae = [sum(r["iae"].values()) for r in ok]
            report = {"seeds": engine.format_seeds(report_seeds), "ok": len(ok), "failed": len(rs) - len(ok)}
            if ok:
                report.update(sum_iae_median=float(np.median(siae)), sum_iae_worst=float(np.max(siae)),
                              isci_median=float(np.median([r["isci"] for r in ok])),
                              tv_us_per_s_median=float(np.median([r["chatter"]["tv_us_per_s_mean"] for r in ok])),
                              at_limit_share_median=float(np.median([r["chatter"]["at_limit_share_mean"] for r in ok])),
                              at_limit_share_max_median=float(np.median([r["chatter"]["at_limit_share_max"]
                                                                         for r in ok])),
                              iae_median={a: float(np.median([r["iae"][a] for r in ok])) for a in DOF_NAMES})
            print(f"  report seeds {report['seeds']}: " + (
                f"sum IAE median {report['sum_iae_median']:.4g} (worst {report['sum_iae_worst']:.4g}), ISCI median "
                f"{report['isci_median']:.4g}, PWM TV median {report['tv_us_per_s_median']:.4g} us/s, "
                if ok else "") + f"{report['failed']} failed", file=sys.stderr, flush=True)
    wall = time.perf_counter() - wall0
    state["wall_s"] = wall
    if args.checkpoint:
        save_checkpoint(args.checkpoint, state)
    from liva_fsw.core.config import toml_comments
    best_g.source = command
    steps = (f"{len(state['iterations'])} iterations (final poll step {state.get('step', args.sigma0):g})" if pattern
             else f"{len(state['generations'])} generations")
    header = (f"Tuned by liva-fsw tune ({'pattern search' if pattern else 'CMA-ES'} on Dask): J {state['start']['J']:.5g} "
              f"-> {state['best']['J']:.5g} over {len(cases)} cases, {steps}, {state['runs']} runs, {wall:.0f} s wall"
              + (f"; {stopped}." if stopped else "."))
    if report and "sum_iae_median" in report:
        header += (f"\nOn the report seeds {report['seeds']}: sum IAE median {report['sum_iae_median']:.4g}, worst "
                   f"{report['sum_iae_worst']:.4g}; ISCI median {report['isci_median']:.4g}; PWM TV median "
                   f"{report['tv_us_per_s_median']:.4g} us/s; at a rail {100 * report['at_limit_share_max_median']:.2g} % "
                   f"of the time (median of the busiest thruster's share); {report['failed']} failed."
                   "\nIAE medians: " + ", ".join(f"{a} {report['iae_median'][a]:.4g}" for a in DOF_NAMES) + ".")
    Path(args.out).write_text(toml_comments(header) + best_g.to_toml())
    summary = {"command": command, "scenario": sname, "controller": args.controller, "cases": len(cases),
               "variables": n, "method": args.method, "popsize": popsize, "generations": len(state["generations"]),
               "iterations": len(state["iterations"]) if pattern else None,
               "stopped": stopped or None,
               "runs": state["runs"], "simulated_s": round(state["simulated_s"], 3), "wall_s": round(wall, 2),
               "simulated_s_per_wall_s": round(state["simulated_s"] / max(wall, 1e-9), 3),
               "J_start": state["start"]["J"], "J_best": state["best"]["J"], "workers": state["workers"],
               "report": report, "out": args.out}
    if args.summary:
        Path(args.summary).write_text(json.dumps(summary, indent=2) + "\n")
    print(f"J: {state['start']['J']:.5g} -> {state['best']['J']:.5g} in {state['runs']} runs "
          f"({state['simulated_s']:.0f} simulated s, {wall:.0f} s wall, "
          f"{summary['simulated_s_per_wall_s']:.3g} simulated s per wall s) on {len(state['workers'])} workers; "
          f"wrote {args.out}")
    return 0


def _label(label: str, layout) -> str:
    """"+3" -> "+y.K_D" (the direction of a poll point, by its variable)."""
    if label[:1] in "+-" and label[1:].isdigit():
        ax, key = layout[int(label[1:])]
        return f"{label[0]}{ax}.{key}"
    return label


def _pattern_loop(args, state, evaluate, client, x_of, layout, zlo, zhi, ncases, checkpoint, wall0) -> str:
    """The pattern search on the engine: replays the checkpoint's iterations (checking that the
    search asks the same points), then iterates; returns why it stopped ("" at --generations)."""
    ps = PatternSearch(zlo, zhi, args.sigma0, _min_step(args), state["start"]["J"], not args.no_extrapolate)
    for it, rec in enumerate(state["iterations"]):
        for phase in ("poll", "extra"):
            if phase == "extra" and ps.phase != "extra":
                if rec.get("extra") is not None:
                    raise ValueError(f"--resume: iteration {it} of the checkpoint has an extrapolation this search "
                                     "would not try; start a new checkpoint")
                break
            pts, _ = ps.ask()
            got = rec.get(phase) or {}
            if len(got.get("z", [])) != len(pts) or (pts and not np.allclose(np.array(pts), np.array(got["z"]),
                                                                            rtol=0, atol=1e-9)):
                raise ValueError(f"--resume: the pattern search asked other points than the checkpoint holds at "
                                 f"iteration {it} ({phase}); start a new checkpoint")
            ps.tell(got["J"])
        if abs(ps.h - float(rec["h"])) > 1e-12 or abs(ps.J - float(rec["J"])) > 1e-12 * max(1.0, abs(ps.J)):
            raise ValueError(f"--resume: replaying iteration {it} gave step {ps.h:g} and J {ps.J:.6g}, the checkpoint "
                             f"holds {rec['h']:g} and {rec['J']:.6g}; start a new checkpoint")
    state["step"] = ps.h
    t_it = time.perf_counter()
    while True:
        if ps.converged:
            return f"poll step {ps.h:g} below --min-step {ps.min_step:g} (converged)"
        if len(state["iterations"]) >= args.generations:
            return ""
        if time.perf_counter() - wall0 > args.max_seconds:
            return "--max-seconds reached"
        it = len(state["iterations"])
        h_before, J_before = ps.h, ps.J
        rec = {"h_poll": h_before}
        moves, failed, nruns = [], 0, 0
        for phase in ("poll", "extra"):
            if phase == "extra" and ps.phase != "extra":
                break
            pts, labels = ps.ask()
            xs = [x_of(z) for z in pts]
            Js, per = evaluate(client, xs, f"i{it}{phase[0]}") if pts else ([], [])
            out = ps.tell(Js)
            failed += sum(r["status"] != "ok" for rs in per for r in rs)
            nruns += len(pts) * ncases
            rec[phase] = {"z": [np.asarray(z).tolist() for z in pts], "J": [float(j) for j in Js],
                          "labels": labels, "accepted": out["accepted"]}
            if out["accepted"] is not None:
                moves.append(_label(out["accepted"], layout))
        rec.update(h=ps.h, J=ps.J, failed_runs=failed)
        rec.setdefault("extra", None)
        state["iterations"].append(rec)
        state["step"] = ps.h
        if ps.J < state["best"]["J"]:
            state["best"] = {"J": float(ps.J), "x": x_of(ps.z).tolist(), "generation": it}
        state["pending"] = {}
        checkpoint(force=True)
        el = time.perf_counter() - wall0
        dt = time.perf_counter() - t_it
        t_it = time.perf_counter()
        polled = rec["poll"]["J"]
        what = (f"moved {' then '.join(moves)} (J {J_before:.5g} -> {ps.J:.5g})" if moves else
                f"no poll point lower, step {h_before:g} -> {ps.h:g}")
        print(f"  iteration {it + 1:3d}/{args.generations}: best J {state['best']['J']:.5g}, step {h_before:g}: {what}"
              f" (poll {min(polled) if polled else float('nan'):.5g} .. median "
              f"{np.median(polled) if polled else float('nan'):.5g} over {len(polled)} points; {failed} of {nruns} "
              f"runs failed), {dt:.0f} s; {state['runs']} runs, {state['simulated_s'] / max(el, 1e-9):.3g} simulated s "
              "per wall s", file=sys.stderr, flush=True)
