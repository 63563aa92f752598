"""Thruster model: PWM <-> thrust <-> current tables (the role of the paper's Figure 4).

The calibration file (TOML) holds, per thruster, a table measured on the bench (or the documented
placeholder shipped in ``liva_fsw/data/thrusters.toml``)::

    [calibration]
    source = "..."            # where the numbers come from
    supply_voltage_v = 16.0
    pwm_min_us = 1100.0
    pwm_neutral_us = 1500.0
    pwm_max_us = 1900.0

    made_by = "..."           # optional: the command that made the file

    [[table]]
    thrusters = ["T1", ...]   # the thrusters this table describes
    pwm_us = [...]            # strictly increasing
    thrust_n = [...]          # strictly increasing (one neutral point stands for the deadband)
    current_a = [...]
    # optional (written by `liva-fsw calib thrusters fit`, see docs/thrusters.md):
    source = "..."                   # what this table was fitted from
    supply_voltage_v = 16.0          # voltage this table was measured at (default: calibration's)
    deadband_us = [1470.0, 1530.0]   # PWM band of zero thrust
    efficient_thrust_n = [-38.3, 40.8]   # efficient range (reverse, forward) [N]
    fit_rms_n = 0.12                 # fit error against the bench data
    fit_rms_pct_fs = 0.26

and, optionally, the thrusters' dynamics (``liva-fsw calib thrusters step`` writes them; a
thruster with no entry gets the documented defaults of ``liva_fsw/data/thruster_dynamics.toml``)::

    [[dynamics]]
    thrusters = ["T1", ...]
    dead_time_s = 0.11                  # new PWM -> first change of thrust
    spin_up_time_constant_s = 0.12      # first order while |thrust| grows
    spin_down_time_constant_s = 0.06    # ... while it falls (toward zero or through it)
    slew_limit_n_per_s = 250.0          # |d thrust / dt| at most this (inf: none)
    source = "..."                      # where the numbers come from
    measured = true                     # fitted from a step response (false: assumed)

The tool writes the deadband as three points, (edge, -1 mN), (neutral, 0), (edge, +1 mN), so the
table stays strictly increasing both ways, a zero demand maps to neutral and the smallest demand
jumps across the deadband.

``force_to_pwm`` is the map at the edge of the pipeline (paper §3.1: "the force demands ... are
converted into PWM signals using the chart in Figure 4"); it is monotone and always returns a
finite PWM inside [pwm_min_us, pwm_max_us].

One definition of each direction, compiled: ``grid_force_to_pwm`` and ``grid_pwm_to_force`` work
on a :class:`ThrusterGrid` (the tables padded for numba) and serve the control tick
(liva_fsw.core.pipeline), the simulated plant (liva_fsw.sim.plant, the TRUE thruster's grid) and
the Python methods of :class:`ThrusterModel` (the daemon).
"""
from __future__ import annotations

from collections import namedtuple
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from numba import njit

from liva_fsw.core.config import ConfigError, Section, load_toml

ThrusterGrid = namedtuple("ThrusterGrid", "thrust_n pwm_us length pwm_min_us pwm_neutral_us pwm_max_us")
ThrusterGrid.__doc__ = """Per-thruster tables padded into (n, L) arrays for the compiled kernels: row i
of ``thrust_n`` / ``pwm_us`` holds ``length[i]`` points; the PWM range [us] commands are clamped to,
and neutral (what a non-finite demand gets)."""


@njit(cache=True)
def table_interp(x, xp, fp, n):
    """np.interp(x, xp[:n], fp[:n]) for one x, without the array np.interp allocates: the same
    arithmetic as NumPy's (flat beyond the ends, fp[j] on a knot, the NaN fall-backs), so the
    same digits."""
    if np.isnan(x):
        return x
    if x < xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo = 0
    hi = n - 1
    while hi - lo > 1:               # xp[lo] <= x < xp[hi]
        mid = (lo + hi) >> 1
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    if xp[lo] == x:
        return fp[lo]
    slope = (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo])
    r = slope * (x - xp[lo]) + fp[lo]
    if np.isnan(r):
        r = slope * (x - xp[lo + 1]) + fp[lo + 1]
        if np.isnan(r) and fp[lo] == fp[lo + 1]:
            r = fp[lo]
    return r


@njit(cache=True)
def grid_force_to_pwm(grid, thrust_n, out):
    """Thrust demand [N] per thruster -> PWM [us] by the table's inverse (interpolation, flat
    beyond the table's ends), clamped to [pwm_min_us, pwm_max_us]; a non-finite demand -> neutral."""
    g_f, g_p, g_n = grid.thrust_n, grid.pwm_us, grid.length   # (a field read in a loop costs a refcount)
    lo, neutral, hi = grid.pwm_min_us, grid.pwm_neutral_us, grid.pwm_max_us
    for i in range(out.shape[0]):
        f = thrust_n[i]
        if not np.isfinite(f):
            out[i] = neutral
            continue
        p = table_interp(f, g_f[i], g_p[i], g_n[i])
        if p < lo:
            p = lo
        elif p > hi:
            p = hi
        out[i] = p


@njit(cache=True)
def grid_pwm_to_force(grid, pwm_us, out):
    """PWM [us] per thruster -> steady-state thrust [N] (table interpolation, flat beyond its ends)."""
    g_f, g_p, g_n = grid.thrust_n, grid.pwm_us, grid.length
    for i in range(out.shape[0]):
        out[i] = table_interp(pwm_us[i], g_p[i], g_f[i], g_n[i])


# Python entry points.  numba types a plain tuple in C but a namedtuple in Python (about 0.3 us
# per field and call), so per-tick callers hand the grid over as ``tuple(grid)`` and these
# rebuild the namedtuple inside compiled code.
@njit(cache=True)
def _force_to_pwm_t(grid_t, thrust_n, out):
    grid_force_to_pwm(ThrusterGrid(*grid_t), thrust_n, out)


@njit(cache=True)
def _pwm_to_force_t(grid_t, pwm_us, out):
    grid_pwm_to_force(ThrusterGrid(*grid_t), pwm_us, out)


@dataclass(frozen=True)
class ThrusterTable:
    pwm_us: np.ndarray
    thrust_n: np.ndarray
    current_a: np.ndarray
    supply_voltage_v: float | None = None
    deadband_us: tuple[float, float] | None = None
    efficient_thrust_n: tuple[float, float] | None = None   # (reverse <= 0, forward >= 0)
    fit_rms_n: float | None = None
    source: str = ""


@dataclass(frozen=True)
class ThrusterDynamics:
    """How a thruster's thrust follows a new PWM (the plant's model of it, and what the bench's
    step response measures): nothing for ``dead_time_s``, then first order toward the PWM's
    steady thrust with ``spin_up_time_constant_s`` while |thrust| grows and
    ``spin_down_time_constant_s`` while it falls, the rate never above ``slew_limit_n_per_s``."""
    dead_time_s: float
    spin_up_time_constant_s: float
    spin_down_time_constant_s: float
    slew_limit_n_per_s: float = float("inf")
    source: str = ""
    measured: bool = False

    #: The ranges a file may give (the loader's validation).
    LIMITS = {"dead_time_s": (0.0, 1.0), "spin_up_time_constant_s": (0.0, 5.0),
              "spin_down_time_constant_s": (0.0, 5.0), "slew_limit_n_per_s": (1.0, float("inf"))}

    def as_dict(self) -> dict:
        return {"dead_time_s": self.dead_time_s, "spin_up_time_constant_s": self.spin_up_time_constant_s,
                "spin_down_time_constant_s": self.spin_down_time_constant_s,
                "slew_limit_n_per_s": self.slew_limit_n_per_s, "source": self.source, "measured": self.measured}


def parse_dynamics(sec, path) -> ThrusterDynamics:
    """One ``[[dynamics]]`` (or ``[dynamics]``) table, validated: every number finite (the slew limit
    may be ``inf``) and inside ``ThrusterDynamics.LIMITS``; errors name the file, key and value."""
    vals = {}
    for key, (lo, hi) in ThrusterDynamics.LIMITS.items():
        if key == "slew_limit_n_per_s" and not sec.has(key):
            vals[key] = float("inf")
            continue
        raw = sec.raw(key)
        if key == "slew_limit_n_per_s" and isinstance(raw, float) and raw == float("inf"):
            vals[key] = raw
            continue
        vals[key] = sec.number(key, lo=lo, hi=min(hi, 1e9))
    # the step fit's provenance (``calib thrusters step`` writes them): checked, not used
    if sec.has("fit_rms_n"):
        sec.number("fit_rms_n", lo=0.0, hi=1e4)
    if sec.has("steps_used"):
        sec.integer("steps_used", lo=0, hi=100000)
    return ThrusterDynamics(vals["dead_time_s"], vals["spin_up_time_constant_s"], vals["spin_down_time_constant_s"],
                            vals["slew_limit_n_per_s"], sec.string("source", ""), sec.boolean("measured", False))


DYNAMICS_DEFAULTS_FILE = "thruster_dynamics.toml"


def default_dynamics(path: str | Path | None = None) -> ThrusterDynamics:
    """The documented default dynamics (``liva_fsw/data/thruster_dynamics.toml``: what is measured
    and what is assumed, with sources)."""
    from liva_fsw.core.config import data_path
    path = Path(path) if path else data_path(DYNAMICS_DEFAULTS_FILE)
    d = parse_dynamics(Section(load_toml(path), path).sub("dynamics"), path)
    return ThrusterDynamics(d.dead_time_s, d.spin_up_time_constant_s, d.spin_down_time_constant_s,
                            d.slew_limit_n_per_s, d.source or f"defaults of {path.name}", d.measured)


@dataclass(frozen=True)
class ThrusterModel:
    """Per-thruster calibration tables and the PWM range.

    ``tables[i]`` belongs to thruster ``names[i]``.  For the numba kernels the tables are also
    packed into padded 2-D arrays (``grid_*``, ``grid_len``).
    """

    names: tuple[str, ...]
    tables: tuple[ThrusterTable, ...]
    pwm_min_us: float
    pwm_neutral_us: float
    pwm_max_us: float
    supply_voltage_v: float
    source: str
    #: per thruster, in the order of ``names`` (the file's ``[[dynamics]]``, else the defaults)
    dynamics: tuple[ThrusterDynamics, ...] = ()

    @property
    def n(self) -> int:
        return len(self.names)

    def force_to_pwm(self, thrust_n: np.ndarray) -> np.ndarray:
        """Thrust demand [N] per thruster -> PWM [us]; monotone, finite, clamped to range.

        A non-finite demand maps to neutral (``grid_force_to_pwm``).
        """
        out = np.empty(self.n)
        _force_to_pwm_t(self._grid_t, self._per_thruster(thrust_n, "thrust_n"), out)
        return out

    def pwm_to_force(self, pwm_us: np.ndarray) -> np.ndarray:
        """PWM [us] -> steady-state thrust [N] per thruster (table interpolation, ``grid_pwm_to_force``)."""
        out = np.empty(self.n)
        _pwm_to_force_t(self._grid_t, self._per_thruster(pwm_us, "pwm_us"), out)
        return out

    def _per_thruster(self, x, what: str) -> np.ndarray:
        v = np.ascontiguousarray(x, dtype=float)
        if v.ndim != 1 or v.shape[0] < self.n:
            raise ValueError(f"{what} must hold one value per thruster ({self.n}), got shape {v.shape}")
        return v

    @cached_property
    def grid(self) -> ThrusterGrid:
        """The tables as one :class:`ThrusterGrid` (built once; the kernels' view of this model)."""
        g_f, g_p, _g_i, g_n = self.grids()
        return ThrusterGrid(g_f, g_p, g_n, float(self.pwm_min_us), float(self.pwm_neutral_us),
                            float(self.pwm_max_us))

    @cached_property
    def _grid_t(self) -> tuple:
        return tuple(self.grid)

    def current(self, thrust_n: np.ndarray) -> np.ndarray:
        """Thrust [N] -> supply current [A] per thruster."""
        thrust_n = np.asarray(thrust_n, dtype=float)
        return np.array([np.interp(thrust_n[i], t.thrust_n, t.current_a) for i, t in enumerate(self.tables)])

    def max_thrust(self) -> tuple[np.ndarray, np.ndarray]:
        """(largest reverse magnitude, largest forward) thrust the tables reach, N."""
        return (np.array([-t.thrust_n[0] for t in self.tables]),
                np.array([t.thrust_n[-1] for t in self.tables]))

    def efficient_thrust(self) -> tuple[np.ndarray, np.ndarray]:
        """(reverse magnitude, forward) largest thrust inside the efficient range, N; a table
        without ``efficient_thrust_n`` counts its whole range as efficient."""
        rev, fwd = self.max_thrust()
        for i, t in enumerate(self.tables):
            if t.efficient_thrust_n is not None:
                rev[i], fwd[i] = -t.efficient_thrust_n[0], t.efficient_thrust_n[1]
        return rev, fwd

    def grids(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tables padded into (n, L) arrays for the compiled kernels: thrust, pwm, current, length."""
        L = max(len(t.pwm_us) for t in self.tables)
        g_f = np.zeros((self.n, L))
        g_p = np.zeros((self.n, L))
        g_i = np.zeros((self.n, L))
        g_n = np.zeros(self.n, dtype=np.int64)
        for i, t in enumerate(self.tables):
            k = len(t.pwm_us)
            g_f[i, :k], g_p[i, :k], g_i[i, :k], g_n[i] = t.thrust_n, t.pwm_us, t.current_a, k
        return g_f, g_p, g_i, g_n


def load_thruster_model(path: str | Path, names: tuple[str, ...]) -> ThrusterModel:
    """Load a calibration file and give every thruster in ``names`` its table."""
    path = Path(path)
    doc = Section(load_toml(path), path)
    cal = doc.sub("calibration")
    cal.use("made_by")                       # the command that wrote the file (calib thrusters fit)
    pmin = cal.number("pwm_min_us", lo=500, hi=2500)
    pneu = cal.number("pwm_neutral_us", lo=pmin, hi=2500)
    pmax = cal.number("pwm_max_us", lo=pneu, hi=2500)
    if not pmin < pneu < pmax:
        raise ConfigError(path, "calibration.pwm_neutral_us", pneu,
                          f"strictly between pwm_min_us={pmin:g} and pwm_max_us={pmax:g}")
    by_name: dict[str, ThrusterTable] = {}
    for sec in doc.sub_list("table"):
        tnames = sec.raw("thrusters")
        if not isinstance(tnames, list) or not all(isinstance(s, str) for s in tnames):
            raise ConfigError(path, sec._key("thrusters"), tnames, "an array of thruster names")
        pwm = sec.vector("pwm_us", lo=pmin, hi=pmax)
        thr = sec.vector("thrust_n", len(pwm), lo=-1e4, hi=1e4)
        cur = sec.vector("current_a", len(pwm), lo=0.0, hi=1000.0)
        if len(pwm) < 2:
            raise ConfigError(path, sec._key("pwm_us"), pwm.tolist(), "at least two points")
        for key, arr in (("pwm_us", pwm), ("thrust_n", thr)):
            bad = np.nonzero(np.diff(arr) <= 0)[0]
            if len(bad):
                k = int(bad[0]) + 1
                raise ConfigError(path, f"{sec._key(key)}[{k}]", float(arr[k]),
                                  f"strictly increasing (previous value {arr[k - 1]:g})")
        extra = {}
        if sec.has("supply_voltage_v"):
            extra["supply_voltage_v"] = sec.number("supply_voltage_v", lo=0, lo_open=True, hi=100.0)
        if sec.has("deadband_us"):
            db = sec.vector("deadband_us", 2, lo=pmin, hi=pmax)
            if not db[0] <= pneu <= db[1]:
                raise ConfigError(path, sec._key("deadband_us"), db.tolist(), f"[low, high] around neutral {pneu:g}")
            extra["deadband_us"] = (float(db[0]), float(db[1]))
        if sec.has("efficient_thrust_n"):
            ef = sec.vector("efficient_thrust_n", 2, lo=-1e4, hi=1e4)
            if not (thr[0] - 1e-6 <= ef[0] <= 0.0 <= ef[1] <= thr[-1] + 1e-6):
                raise ConfigError(path, sec._key("efficient_thrust_n"), ef.tolist(),
                                  f"[reverse <= 0, forward >= 0] inside the table's {thr[0]:g}..{thr[-1]:g} N")
            extra["efficient_thrust_n"] = (float(ef[0]), float(ef[1]))
        if sec.has("fit_rms_n"):
            extra["fit_rms_n"] = sec.number("fit_rms_n", lo=0, hi=1e4)
        sec.use("fit_rms_pct_fs", "fit_max_abs_err_n", "fit_max_pct_fs")   # the fit's report
        extra["source"] = sec.string("source", "")
        for nm in tnames:
            if nm in by_name:
                raise ConfigError(path, sec._key("thrusters"), nm, "each thruster in one table only")
            by_name[nm] = ThrusterTable(pwm, thr, cur, **extra)
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ConfigError(path, "table[].thrusters", missing, f"a table for every thruster {list(names)}")
    dyn: dict[str, ThrusterDynamics] = {}
    for sec in (doc.sub_list("dynamics") if doc.has("dynamics") else []):
        dnames = sec.raw("thrusters")
        if not isinstance(dnames, list) or not dnames or not all(isinstance(x, str) for x in dnames):
            raise ConfigError(path, sec._key("thrusters"), dnames, "an array of thruster names")
        d = parse_dynamics(sec, path)
        for nm in dnames:
            if nm in dyn:
                raise ConfigError(path, sec._key("thrusters"), nm, "each thruster in one dynamics table only")
            if nm not in by_name:
                raise ConfigError(path, sec._key("thrusters"), nm, f"a thruster with a table ({sorted(by_name)})")
            dyn[nm] = d
    default = default_dynamics() if any(n not in dyn for n in names) else None
    model = ThrusterModel(tuple(names), tuple(by_name[n] for n in names), pmin, pneu, pmax,
                         cal.number("supply_voltage_v", lo=0, lo_open=True, hi=100.0),
                         cal.string("source", "unknown"), tuple(dyn.get(n, default) for n in names))
    doc.finish()
    return model
