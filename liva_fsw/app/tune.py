"""``liva-fsw tune``: gains by constrained optimisation (the paper's *fmincon* step, §4).

The paper tunes K_P, K_I, K_D, alpha and beta "by performing optimization, as described in [26]
... using a nonlinear programming solver such as fmincon".  fmincon offers SQP with
finite-difference gradients; the scipy analogue is SLSQP, used here.  Its first step is a full
quasi-Newton step on an identity Hessian, i.e. the raw gradient: on this objective that jumps into
diverging gains.  So J is scaled by the gradient measured at the start, making the first step at
most ``--first-step`` (0.1 decade) in any gain; BFGS takes over from there.  (scipy's
trust-constr was tried too: its interior-point barrier rejected every step on these runs.)

* decision variables: log10 of K_P, K_I, K_D per axis (gains are positive and span decades), and
  alpha, beta per feed-forward axis (2-DOF axes only); the ultra-local model's ``a`` is not tuned
  (the paper sets it by trial and error; it stays as in the gains file);
* alpha and beta enter as alpha K_P y* with y* up to 10 m, so they are optimised as
  alpha/ALPHA_SCALE (ALPHA_SCALE = 0.02): a 0.1 step is then a 0.002 change;
* ``--start-from FILE`` starts from another controller's gains (K_P, K_I, K_D, a, estimator):
  the hybrid and the 2-DOF i-PID are the i-PID plus feed-forward, so they start from the tuned
  i-PID with alpha = beta = 0;
* bounds: each log-gain within +-``--span`` decades of the starting gains (default 0.7, a
  factor of 5, and inside GAIN_LIMITS), alpha, beta in [-1, 1];
* scaling: J / (max|grad J(x0)| / first_step), see above;
* objective: J = sum_axes IAE_j + w_effort ISCI (the paper's Tables 2-5 figures), from a full
  closed-loop run of the chosen scenario and seed;
* stability guard: a run that diverges (position error > 5 m) or goes non-finite is stopped
  early and charged a penalty that grows with how early it failed, and the inequality constraint
  "peak position error <= --max-error" keeps the optimiser away from marginal gains;
* both cores: the finite-difference gradient's runs go to a process pool (``--workers``).

The result is written as a gains file whose ``source`` line records the command.
"""
from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from liva_fsw.app.cli.ranges import bounded
from liva_fsw.core.constants import DOF_NAMES, KINDS, SCENARIOS

DIVERGE_M = 5.0
ALPHA_SCALE = 0.02


def register(sub) -> None:
    p = sub.add_parser("tune", help="optimise controller gains on a scenario (SLSQP, the paper's fmincon step)")
    p.add_argument("--scenario", default="tracking", help=" | ".join(SCENARIOS) + " | a .toml path")
    p.add_argument("--controller", default="hybrid", choices=KINDS)
    p.add_argument("--gains", default=None, help="starting gains file (default: the shipped one)")
    p.add_argument("--start-from", default=None, metavar="FILE",
                   help="start from another controller's gains file (K_P, K_I, K_D, a, estimator settings)")
    p.add_argument("--seed", type=bounded("--seed", 0, 2**32 - 1, integer=True), default=None)
    p.add_argument("--duration", type=bounded("--duration", 0.0, 86400.0, lo_open=True, unit="s"), default=None, help="simulated seconds per run (default: scenario's)")
    p.add_argument("--maxiter", type=bounded("--maxiter", 1, 100000, integer=True), default=15, help="optimiser iterations (default 15)")
    p.add_argument("--max-seconds", type=bounded("--max-seconds", 0.0, 1e7, lo_open=True, unit="s"), default=570.0, help="stop after this wall time (default 570)")
    p.add_argument("--effort-weight", type=bounded("--effort-weight", 0.0, 1e6), default=0.005, help="weight of ISCI in the objective")
    p.add_argument("--max-error", type=bounded("--max-error", 0.0, 1000.0, lo_open=True, unit="m"), default=2.0, help="constraint: peak position error [m]")
    p.add_argument("--workers", type=bounded("--workers", 1, 256, integer=True), default=min(2, os.cpu_count() or 1))
    p.add_argument("--span", type=bounded("--span", 0.0, 10.0, lo_open=True), default=0.7, help="log10 bounds around the start (default 0.7)")
    p.add_argument("--first-step", type=bounded("--first-step", 0.0, 10.0, lo_open=True), default=0.1, help="largest first step, log10 units (default 0.1)")
    p.add_argument("-o", "--out", required=True, help="gains file to write")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------------------------
# worker side (module-level so ProcessPoolExecutor can pickle it)

_CACHE: dict = {}


def _setup(spec: dict):
    key = (spec["scenario"], spec["controller"], spec["gains"])
    if key not in _CACHE:
        from liva_fsw.core.controllers import gains_scenario, load_gains
        from liva_fsw.sim.scenarios import load_scenario
        from liva_fsw.core.vehicle import load_vehicle
        _CACHE.clear()
        sc = load_scenario(spec["scenario"])
        _CACHE[key] = (sc, load_vehicle(), load_gains(spec["controller"], spec["gains"], scenario=gains_scenario(sc.name)))
    return _CACHE[key]


def apply_x(gains, x: np.ndarray, layout: list[tuple[str, str]]):
    g = type(gains)(gains.kind, gains.G.copy(), gains.window_position_s, gains.window_attitude_s,
                    gains.use_current_feedforward, gains.integral_limit, gains.source)
    for val, (axis, key) in zip(x, layout):
        v = 10.0 ** val if key in ("K_P", "K_I", "K_D") else float(val) * ALPHA_SCALE
        g.set(axis, **{key: float(np.clip(v, *_limits(key)))})
    return g


def _limits(key):
    from liva_fsw.core.controllers import GAIN_LIMITS
    return GAIN_LIMITS[key]


def evaluate(x: np.ndarray, spec: dict) -> tuple[float, float]:
    """(objective, peak position error) of one closed-loop run with the gains x."""
    from liva_fsw.core.metrics import tracking_error
    from liva_fsw.sim.runner import simulate
    sc, vehicle, base = _setup(spec)
    g = apply_x(base, np.asarray(x), spec["layout"])
    r = simulate(sc, spec["controller"], seed=spec["seed"], duration_s=spec["duration"], gains=g,
                 vehicle=vehicle, diverge_m=DIVERGE_M)
    total = (spec["duration"] or sc.duration_s)
    if r.status != "ok" or r.n < 2:
        frac_left = 1.0 - r.n * r.dt / total
        return 1e3 * (1.0 + frac_left), DIVERGE_M * (1.0 + frac_left)
    m = r.metrics
    J = sum(m["iae"].values()) + spec["effort_weight"] * m["isci"]
    peak = float(np.max(np.abs(tracking_error(r.log["eta"], r.log["ref"])[:, :3])))
    return float(J), peak


# ---------------------------------------------------------------------------------------------


def layout_for(kind: str) -> list[tuple[str, str]]:
    from liva_fsw.core.controllers import modes_for
    modes = modes_for(kind)
    lay = []
    for j, ax in enumerate(DOF_NAMES):
        lay += [(ax, "K_P"), (ax, "K_I"), (ax, "K_D")]
        if modes[j] == 2:
            lay += [(ax, "alpha"), (ax, "beta")]
    return lay


def run(args) -> int:
    from scipy.optimize import minimize

    from liva_fsw.core.controllers import gains_scenario, load_gains
    spec = {"scenario": args.scenario, "controller": args.controller, "gains": args.gains,
            "seed": args.seed, "duration": args.duration, "effort_weight": args.effort_weight,
            "layout": layout_for(args.controller)}
    from liva_fsw.sim.scenarios import load_scenario
    base = load_gains(args.controller, args.gains, scenario=gains_scenario(load_scenario(args.scenario).name))
    if args.start_from:
        from liva_fsw.core.config import load_toml
        from liva_fsw.core.controllers import ROW
        other = load_gains(load_toml(args.start_from).get("controller", ""), args.start_from)
        for key in ("K_P", "K_I", "K_D", "a"):
            base.G[ROW[key]] = other.G[ROW[key]]
        base.window_position_s, base.window_attitude_s = other.window_position_s, other.window_attitude_s
        base.use_current_feedforward = other.use_current_feedforward
        base.integral_limit = other.integral_limit
        import tempfile
        tmp = tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False)
        tmp.write(base.to_toml())
        tmp.close()
        spec["gains"] = tmp.name          # the workers start from the same gains
    lay = spec["layout"]
    x0, lo, hi = [], [], []
    for ax, key in lay:
        v = base.get(ax, key)
        if key in ("K_P", "K_I", "K_D"):
            lv = np.log10(max(v, 1e-4))
            x0.append(lv)
            lo.append(max(lv - args.span, np.log10(1e-4)))
            hi.append(min(lv + args.span, np.log10(_limits(key)[1])))
        else:
            x0.append(float(np.clip(v / ALPHA_SCALE, -50, 50)))
            lo.append(-50.0)
            hi.append(50.0)
    x0 = np.array(x0)
    h = 0.02
    pool = ProcessPoolExecutor(max_workers=max(1, args.workers))
    memo: dict = {}
    t_start = time.perf_counter()
    n_runs = [0]
    best = [np.inf, x0.copy()]

    def batch(xs):
        todo = [x for x in xs if x.tobytes() not in memo]
        for x, res in zip(todo, pool.map(evaluate, todo, [spec] * len(todo))):
            memo[x.tobytes()] = res
            n_runs[0] += 1
            if res[0] < best[0] and res[1] <= args.max_error:
                best[0], best[1] = res[0], x.copy()
        return [memo[x.tobytes()] for x in xs]

    def fd_points(x):
        pts = [x.copy()]
        for i in range(len(x)):
            xp = x.copy()
            xp[i] = min(x[i] + h, hi[i]) if x[i] + h <= hi[i] else x[i] - h
            pts.append(xp)
        return pts

    scale = [1.0]

    def fun(x):
        return batch([np.asarray(x, float)])[0][0] / scale[0]

    def jac(x):
        x = np.asarray(x, float)
        pts = fd_points(x)
        res = batch(pts)
        f0 = res[0][0]
        return np.array([(r[0] - f0) / (p[i] - x[i]) for i, (p, r) in enumerate(zip(pts[1:], res[1:]))]) / scale[0]

    def con(x):
        return args.max_error - batch([np.asarray(x, float)])[0][1]

    def con_jac(x):
        x = np.asarray(x, float)
        pts = fd_points(x)
        res = batch(pts)
        c0 = args.max_error - res[0][1]
        return np.array([((args.max_error - r[1]) - c0) / (p[i] - x[i]) for i, (p, r) in enumerate(zip(pts[1:], res[1:]))])

    it = [0]

    class Timeout(Exception):
        pass

    def callback(xk):
        it[0] += 1
        f = fun(xk) * scale[0]
        el = time.perf_counter() - t_start
        print(f"  iteration {it[0]:3d}: J = {f:.5g}  (best {best[0]:.5g}, {n_runs[0]} runs, {el:.0f} s)",
              file=sys.stderr, flush=True)
        if el > args.max_seconds:
            raise Timeout

    f0 = fun(x0)
    g0 = jac(x0)
    scale[0] = max(float(np.max(np.abs(g0))) / args.first_step, 1e-9)
    print(f"tune {args.controller} on {args.scenario}: {len(x0)} variables, start J = {f0:.5g}",
          file=sys.stderr, flush=True)
    try:
        minimize(fun, x0, jac=jac, bounds=list(zip(lo, hi)), method="SLSQP", callback=callback,
                 constraints=[{"type": "ineq", "fun": con, "jac": con_jac}],
                 options={"maxiter": args.maxiter, "ftol": 1e-7})
    except Timeout:
        print("  stopped: --max-seconds reached", file=sys.stderr)
    finally:
        pool.shutdown()
    xb = best[1]
    g = apply_x(base, xb, lay)
    cmd = (f"liva-fsw tune --scenario {args.scenario} --controller {args.controller}"
           + (f" --start-from {args.start_from}" if args.start_from else "")
           + (f" --seed {args.seed}" if args.seed is not None else "")
           + (f" --duration {args.duration:g}" if args.duration else "")
           + f" --maxiter {args.maxiter} --max-seconds {args.max_seconds:g} --effort-weight {args.effort_weight:g} --max-error {args.max_error:g}")
    g.source = f"{cmd}  (J {f0:.4g} -> {best[0]:.4g}, {n_runs[0]} runs, {time.perf_counter() - t_start:.0f} s)"
    Path(args.out).write_text(g.to_toml())
    print(f"J: {f0:.5g} -> {best[0]:.5g} in {n_runs[0]} runs, {time.perf_counter() - t_start:.0f} s; wrote {args.out}")
    return 0
