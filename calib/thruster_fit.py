"""Thruster identification: the fitting half (paper §2.5, eq. 18, Figure 4).

Input is a table of steady-state points -- from a bench sweep (``liva-fsw calib thrusters sweep``)
or in the shape manufacturers publish (PWM in us, thrust in kgf or N, current in A, one or several
supply voltages).  :func:`read_table` reads and checks it; :func:`fit_thruster` fits it;
:func:`calibration_table` samples the fit into the table the vehicle's thruster model loads
(``liva_fsw.core.thruster``), :func:`write_calibration` writes that file and :func:`plot_figure4`
draws Figure 4.  The command line is ``liva-fsw calib thrusters fit`` (``liva_fsw.app.cli.calib_thrusters``).

The fit (why this one)
----------------------
PWM -> thrust is fitted per branch (reverse below the deadband, forward above it) as a *monotone
least-squares cubic B-spline*: ``f(x) = sum_j c_j B_j(x)`` on ``x = |pwm - edge| / span``, with
``c_0 = 0`` (zero thrust at the deadband edge) and ``c_j = c_{j-1} + d_j``, ``d_j >= eps > 0``.
Non-decreasing B-spline coefficients make the spline non-decreasing, so the fit is strictly
monotone by construction and its inverse thrust -> PWM (what the allocator needs) exists
everywhere; the problem stays linear (scipy ``nnls``), so it is fast and has one optimum.
Compared with the alternatives:

* PCHIP through the points is monotone only if the data are, and it reproduces every noise
  wiggle of a bench sweep (and the 1-2 point non-monotonicities at full throttle of the T200
  tables);
* isotonic regression is monotone but a staircase: its flat steps have no inverse;
* a polynomial / physical ``F = k |n| n`` model is smooth but cannot follow the ESC's real shape
  within 1 % of full scale.

The deadband edges are fitted too: each edge is searched on a 1 us grid for the least total squared
error, with the rows inside the deadband predicted as zero thrust.  Thrust -> current uses the same
monotone spline (with a free, non-negative idle current).  Rows that disagree with the fit by more
than ``max(6 sigma_robust, 2 % of full scale)`` are reported as outliers, by row, and left out of a
second fit.

Efficient range (how it is defined here)
----------------------------------------
Momentum theory for an ideal propeller gives ``F ~ P**(2/3)``, i.e. thrust per watt
``eta = |F|/P ~ |F|**(-1/2)``.  Per branch, ``k = median(eta * sqrt|F|)`` is taken over the mid range
(20-70 % of the branch's largest thrust); the efficient range is the thrust range, from the deadband
out, over which ``eta * sqrt|F| / k`` stays at or above ``1 - tolerance`` (default 10 %) -- beyond
it extra electrical power buys markedly less thrust than the propeller law promises (saturation,
the "fluctuation at 85-98 % duty" of the paper's Figure 4).  Its largest thrust is the paper's
"about 40 N" figure.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from scipy.interpolate import BSpline
from scipy.optimize import nnls

from liva_fsw.core.config import toml_text
from liva_fsw.core.constants import STANDARD_GRAVITY_M_S2

KGF_N = STANDARD_GRAVITY_M_S2   # 1 kgf in N (exact, by definition: g_0 times 1 kg)
LBF_N = 4.4482216152605  # 1 lbf in N

# accepted header names -> (quantity, factor to SI)
_HEADERS = {
    "pwm_us": ("pwm_us", 1.0), "pwm": ("pwm_us", 1.0), "pwm (us)": ("pwm_us", 1.0), "pwm (µs)": ("pwm_us", 1.0),
    "duty_pct": ("duty_pct", 1.0), "duty (%)": ("duty_pct", 1.0),
    "thrust_n": ("thrust", 1.0), "force (n)": ("thrust", 1.0),
    "thrust_kgf": ("thrust", KGF_N), "force (kg f)": ("thrust", KGF_N), "force (kgf)": ("thrust", KGF_N),
    "thrust_g": ("thrust", KGF_N / 1000.0), "thrust_lbf": ("thrust", LBF_N),
    "current_a": ("current", 1.0), "current (a)": ("current", 1.0), "current_ma": ("current", 1e-3),
    "voltage_v": ("voltage", 1.0), "voltage (v)": ("voltage", 1.0),
    "power_w": ("power", 1.0), "power (w)": ("power", 1.0),
    "efficiency_g_per_w": ("efficiency", 1.0), "efficiency (g/w)": ("efficiency", 1.0),
    "thrust_std_n": ("thrust_std", 1.0), "direction": ("direction", 1.0), "n_samples": ("n_samples", 1.0),
}


class TableError(ValueError):
    """A table cannot be used; the message names the file, the row (file line) and the column."""


def _decimals(texts) -> int:
    """Digits after the decimal point of the most precise value in a column's text."""
    best = 0
    for t in texts:
        t = t.strip().lower()
        mant = t.split("e")[0]
        if "." in mant:
            best = max(best, len(mant.split(".")[1]))
    return best


def _measured_thrust_column(name: str, hdr_line: int, cands: list[tuple[int, float, str]], rows: list[list[str]]):
    """Several thrust columns (a maker's sheet with kgf and lbf): they must agree; the one that
    was measured is used -- the other is its conversion, rounded to fewer digits, which shows as
    each derived value being the measured one times the unit factor to within its own rounding.
    If that does not tell them apart, the most precise column wins (then SI, kgf, g, lbf order).
    Returns the column and a note saying which was used."""
    def values(j, fac):
        out = []
        for r in rows:
            try:
                out.append(float(r[j]) * fac)
            except (ValueError, IndexError):
                out.append(float("nan"))
        return np.asarray(out)

    vals = {c[2]: values(c[0], c[1]) for c in cands}
    dec = {c[2]: _decimals(r[c[0]] for r in rows if c[0] < len(r)) for c in cands}
    names = [c[2] for c in cands]
    ref = names[0]
    for other in names[1:]:
        a, b = vals[ref], vals[other]
        ok = np.isfinite(a) & np.isfinite(b)
        # agree within the rounding of the coarser column (half a unit of its last digit, in N)
        fac_b = next(c[1] for c in cands if c[2] == other)
        fac_a = cands[0][1]
        tol = 0.5 * max(10.0 ** -dec[ref] * fac_a, 10.0 ** -dec[other] * fac_b) + 1e-9
        bad = np.nonzero(ok & (np.abs(a - b) > 2 * tol))[0]
        if len(bad):
            k = int(bad[0])
            raise TableError(f"{name}: row {hdr_line + 1 + k}: thrust columns {ref!r} and {other!r} disagree "
                             f"({a[k]:.5g} N vs {b[k]:.5g} N): give one thrust column")

    def derived(x: str) -> bool:
        """x is a more precise column y converted to x's unit and rounded to x's decimals."""
        fx = next(c[1] for c in cands if c[2] == x)
        for y in names:
            if y == x or dec[y] <= dec[x]:
                continue
            raw_x, conv = vals[x] / fx, vals[y] / fx
            ok = np.isfinite(raw_x) & np.isfinite(conv)
            if ok.any() and np.all(np.abs(raw_x[ok] - conv[ok]) <= 0.5 * 10.0 ** -dec[x] + 1e-9):
                return True
        return False

    order = {"n": 0, "kgf": 1, "g": 2, "lbf": 3}
    measured = [x for x in names if not derived(x)] or names
    pick = sorted(measured, key=lambda x: (-dec[x], order.get(x.lower().rsplit("_", 1)[-1], 9)))[0]
    col = next(c for c in cands if c[2] == pick)
    others = ", ".join(repr(x) for x in names if x != pick)
    return col, (f"thrust from {pick!r} (the measured column; {others} {'agrees' if len(names) == 2 else 'agree'} with it"
                 + (" as its conversion" if len(measured) < len(names) else "") + ")")


@dataclass
class Issue:
    level: str          # "warning" or "error"
    row: int | None     # line number in the file (1 = header), None for the whole table
    message: str

    def __str__(self) -> str:
        where = f"row {self.row}: " if self.row is not None else ""
        return f"{self.level}: {where}{self.message}"


@dataclass
class Table:
    """Steady-state points of one thruster at one supply voltage (SI units)."""
    source: str
    voltage_v: float
    pwm_us: np.ndarray
    thrust_n: np.ndarray
    current_a: np.ndarray
    rows: np.ndarray                      # file line of every point (for messages)
    current_ok: np.ndarray                # False where the row's current is not to be trusted
    thrust_std_n: np.ndarray | None = None
    direction: np.ndarray | None = None   # +1 sweeping up, -1 sweeping down, 0 unknown
    issues: list[Issue] = field(default_factory=list)
    comments: list[str] = field(default_factory=list)   # the file's '#' lines (a sweep's provenance)
    n_samples: np.ndarray | None = None   # readings averaged into each row (a sweep)
    voltage_rows: np.ndarray | None = None   # each row's measured supply voltage (sags with current)


def _pwm_from_duty(duty: np.ndarray, pmin: float, pneu: float, pmax: float) -> np.ndarray:
    """Signed duty cycle % (Figure 4's axis: -100 = pwm_min, 0 = neutral, +100 = pwm_max) -> us."""
    return np.where(duty >= 0, pneu + duty / 100.0 * (pmax - pneu), pneu + duty / 100.0 * (pneu - pmin))


def duty_from_pwm(pwm: np.ndarray, pmin: float = 1100.0, pneu: float = 1500.0, pmax: float = 1900.0) -> np.ndarray:
    pwm = np.asarray(pwm, dtype=float)
    return np.where(pwm >= pneu, 100.0 * (pwm - pneu) / (pmax - pneu), 100.0 * (pwm - pneu) / (pneu - pmin))


def read_table(path: str | Path, *, voltage_v: float | None = None, pwm_min_us: float = 1100.0,
               pwm_neutral_us: float = 1500.0, pwm_max_us: float = 1900.0) -> list[Table]:
    """Read a sweep summary or a manufacturer's table; one :class:`Table` per supply voltage.

    Columns (header names, case-insensitive; the unit is part of the name): ``pwm_us`` or
    ``duty_pct``; ``thrust_n`` / ``thrust_kgf`` / ``thrust_g`` / ``thrust_lbf``; ``current_a`` /
    ``current_ma``; optional ``voltage_v`` (else ``voltage_v=`` must be given), ``power_w``,
    ``efficiency_g_per_w`` (both used to cross-check the units), ``direction``, ``thrust_std_n``.
    Raises :class:`TableError` for what cannot be used; problems the fit can live with are
    returned as warnings in ``Table.issues``.
    """
    path = Path(path)
    name = str(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            lines = list(csv.reader(fh))
    except FileNotFoundError:
        raise TableError(f"{name}: file does not exist") from None
    except UnicodeDecodeError as exc:
        raise TableError(f"{name}: not a text (UTF-8) CSV file: {exc}") from None
    comments = [",".join(r).lstrip()[1:].strip() for r in lines if r and r[0].lstrip().startswith("#")]
    lines = [(i + 1, r) for i, r in enumerate(lines) if r and not (len(r) == 1 and not r[0].strip())
             and not r[0].lstrip().startswith("#")]
    if not lines:
        raise TableError(f"{name}: empty file")
    hdr_line, header = lines[0]
    if "phase" in [h.strip().lower() for h in header]:
        raise TableError(f"{name}: row {hdr_line}: this is a sweep's raw-sample file (it has a 'phase' column: "
                         "ramp and settle samples are transients); fit the per-step file written next to it")
    cols: dict[str, tuple[int, float, str]] = {}
    thrust_cols: list[tuple[int, float, str]] = []
    for j, h in enumerate(header):
        key = h.strip().lower()
        if key in _HEADERS:
            q, fac = _HEADERS[key]
            if q == "thrust":
                thrust_cols.append((j, fac, h.strip()))
                continue
            if q in cols:
                raise TableError(f"{name}: row {hdr_line}: columns {cols[q][2]!r} and {h.strip()!r} both give {q}")
            cols[q] = (j, fac, h.strip())
    thrust_note = None
    if len(thrust_cols) == 1:
        cols["thrust"] = thrust_cols[0]
    elif thrust_cols:
        cols["thrust"], thrust_note = _measured_thrust_column(name, hdr_line, thrust_cols, [r for _, r in lines[1:]])
    missing = [q for q in ("thrust", "current") if q not in cols]
    if "pwm_us" not in cols and "duty_pct" not in cols:
        missing.insert(0, "pwm_us (or duty_pct)")
    if missing:
        raise TableError(f"{name}: row {hdr_line}: missing column(s) {', '.join(missing)}; header is "
                         f"{[h.strip() for h in header]}; accepted names: pwm_us|duty_pct, "
                         "thrust_n|thrust_kgf|thrust_g|thrust_lbf, current_a|current_ma, voltage_v")
    if "voltage" not in cols and voltage_v is None:
        raise TableError(f"{name}: no voltage_v column: give the supply voltage (--voltage)")
    data: dict[str, list[float]] = {q: [] for q in cols}
    rows: list[int] = []
    for ln, r in lines[1:]:
        rec = {}
        for q, (j, fac, h) in cols.items():
            if j >= len(r) or not r[j].strip():
                raise TableError(f"{name}: row {ln}: column {h!r} is empty (the row has {len(r)} fields)")
            try:
                v = float(r[j]) * fac
            except ValueError:
                raise TableError(f"{name}: row {ln}: column {h!r} = {r[j]!r} is not a number") from None
            if not math.isfinite(v):
                raise TableError(f"{name}: row {ln}: column {h!r} = {r[j]!r} is not finite")
            rec[q] = v
        for q, v in rec.items():
            data[q].append(v)
        rows.append(ln)
    if not rows:
        raise TableError(f"{name}: header only, no data rows")
    arr = {q: np.asarray(v) for q, v in data.items()}
    rows_a = np.asarray(rows)
    # --- unit plausibility --------------------------------------------------------------------
    if "pwm_us" in arr:
        pwm = arr["pwm_us"]
        if np.all(np.abs(pwm) <= 100.0):
            raise TableError(f"{name}: column {cols['pwm_us'][2]!r} holds {pwm.min():g}..{pwm.max():g}: "
                             "that is a duty cycle in %, not microseconds; name the column duty_pct")
        bad = np.nonzero((pwm < 500) | (pwm > 2500))[0]
        if len(bad):
            k = bad[0]
            raise TableError(f"{name}: row {rows_a[k]}: pwm_us = {pwm[k]:g} is outside 500..2500 us")
    else:
        duty = arr["duty_pct"]
        bad = np.nonzero(np.abs(duty) > 100.0)[0]
        if len(bad):
            raise TableError(f"{name}: row {rows_a[bad[0]]}: duty_pct = {duty[bad[0]]:g} is outside -100..100")
        arr["pwm_us"] = _pwm_from_duty(duty, pwm_min_us, pwm_neutral_us, pwm_max_us)
    thr, cur = arr["thrust"], arr["current"]
    th_name = cols["thrust"][2]
    fmax = float(np.max(np.abs(thr)))
    if fmax == 0.0:
        raise TableError(f"{name}: column {th_name!r} is zero everywhere")
    # a thruster small enough to carry by hand makes 0.05 .. 2000 N; outside that the unit is wrong
    if fmax > 2000.0:
        raise TableError(f"{name}: column {th_name!r} reaches {fmax:g} N after conversion from its header "
                         "unit: implausible; the values look like grams or the header's unit is wrong")
    if fmax < 0.05:
        raise TableError(f"{name}: column {th_name!r} only reaches {fmax:g} N: the header's unit looks wrong")
    # a current sensor's zero offset may read a little below zero at rest: warn and clip; more is an error
    neg_tol = max(0.05, 0.01 * float(cur.max()))
    bad = np.nonzero(cur < -neg_tol)[0]
    if len(bad):
        raise TableError(f"{name}: row {rows_a[bad[0]]}: {cols['current'][2]} = {cur[bad[0]]:g} is negative "
                         f"(more than the {neg_tol:g} A a sensor offset explains)")
    early_issues = [Issue("warning", int(rows_a[k]), f"{cols['current'][2]} = {cur[k]:g} A below zero "
                          "(sensor offset?): read as 0") for k in np.nonzero(cur < 0)[0]]
    cur = np.maximum(cur, 0.0)
    if cur.max() > 500.0:
        raise TableError(f"{name}: column {cols['current'][2]!r} reaches {cur.max():g} A: implausible; "
                         "the values look like mA (name the column current_ma)")
    if "voltage" in arr:
        volt = arr["voltage"]
        if np.any(volt <= 0):
            k = int(np.nonzero(volt <= 0)[0][0])
            raise TableError(f"{name}: row {rows_a[k]}: voltage_v = {volt[k]:g} is not positive")
        if voltage_v is not None:
            near = np.abs(volt - voltage_v) <= max(1.0, 0.05 * voltage_v)
            if not near.any():
                raise TableError(f"{name}: --voltage {voltage_v:g} V but the table holds "
                                 f"{', '.join(f'{v:g}' for v in _clusters(volt)[1])} V")
    else:
        volt = np.full(len(rows_a), float(voltage_v))
    issues: list[Issue] = list(early_issues)
    if thrust_note:
        issues.append(Issue("info", None, thrust_note))
    current_ok = np.ones(len(rows_a), dtype=bool)
    if "power" in arr:
        powr = arr["power"]
        vi = volt * cur
        big = powr > 5.0
        if big.sum() >= 3:
            ratio = float(np.median(vi[big] / powr[big]))
            if abs(ratio - 1.0) > 0.05:
                raise TableError(f"{name}: voltage_v * {cols['current'][2]} is {ratio:.4g} x power_w (median over "
                                 f"{int(big.sum())} rows): the current or power column's unit does not match its header")
        for k in np.nonzero(np.abs(vi - powr) > np.maximum(0.05 * powr, 0.05))[0]:
            current_ok[k] = False
            issues.append(Issue("warning", int(rows_a[k]),
                                f"{cols['current'][2]} = {cur[k]:g} A but power_w / voltage_v = {powr[k] / volt[k]:.4g} A; "
                                "the current of this row is left out of the current fit"))
        if "efficiency" in arr:
            eff = arr["efficiency"]
            ok = (powr > 5.0) & (eff > 0)
            if ok.sum() >= 3:
                ratio = float(np.median(np.abs(thr[ok]) / KGF_N * 1000.0 / powr[ok] / eff[ok]))
                if abs(ratio - 1.0) > 0.05:
                    hint = ""
                    for fac, what in ((KGF_N, "N read as kgf"), (1 / KGF_N, "kgf read as N"),
                                      (1000.0, "kgf read as g"), (1e-3, "g read as kgf")):
                        if abs(ratio / fac - 1.0) < 0.05:
                            hint = f" (the values look like {what})"
                    raise TableError(f"{name}: column {th_name!r} disagrees with efficiency_g_per_w by a factor "
                                     f"{ratio:.4g}{hint}: the thrust unit does not match its header")
    # thrust per watt: bollard thrusters make ~5-60 g/W above 50 W; a unit slip (N in a kgf
    # column, g in an N column) lands far outside
    pw = volt * cur
    hp = pw > 50.0
    if hp.sum() >= 3:
        gpw = float(np.median(np.abs(thr[hp]) / KGF_N * 1000.0 / pw[hp]))
        if gpw > 150.0 or gpw < 1.0:
            raise TableError(f"{name}: column {th_name!r} gives {gpw:.3g} g/W (median over rows above 50 W): "
                             "implausible for a thruster (expected about 5-60 g/W); the thrust unit does not "
                             "match its header")
    labels, nominal = _clusters(volt)
    out = []
    for g, vnom in enumerate(nominal):
        if voltage_v is not None and abs(vnom - voltage_v) > max(1.0, 0.05 * voltage_v):
            continue
        m = labels == g
        t = Table(source=name, voltage_v=float(vnom), pwm_us=arr["pwm_us"][m], thrust_n=thr[m],
                  current_a=cur[m], rows=rows_a[m], current_ok=current_ok[m],
                  thrust_std_n=arr["thrust_std"][m] if "thrust_std" in arr else None,
                  direction=np.sign(arr["direction"][m]).astype(int) if "direction" in arr else None,
                  issues=[i for i in issues if i.row is None or i.row in set(rows_a[m].tolist())], comments=comments,
                  n_samples=arr["n_samples"][m] if "n_samples" in arr else None, voltage_rows=volt[m])
        out.append(_merge_duplicates(t))
    return out


def _clusters(volt: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """Group supply voltages: a gap of more than 1 V starts a new group (battery sag stays in one)."""
    u = np.unique(volt)
    splits = np.nonzero(np.diff(u) > 1.0)[0]
    edges = np.concatenate([[u[0] - 1], (u[splits] + u[splits + 1]) / 2, [u[-1] + 1]])
    labels = np.searchsorted(edges, volt) - 1
    nominal = [round(float(np.median(volt[labels == g])), 2) for g in range(len(edges) - 1)]
    return labels, nominal


def _merge_duplicates(t: Table) -> Table:
    """Average rows with the same PWM.  Up and down sweep rows at one PWM are expected (hysteresis);
    any other repetition is named in a warning."""
    order = np.argsort(t.pwm_us, kind="stable")
    pwm = t.pwm_us[order]
    uniq, start, count = np.unique(pwm, return_index=True, return_counts=True)
    if len(uniq) == len(pwm):
        return _reorder(t, order)
    thr, cur, rows = t.thrust_n[order], t.current_a[order], t.rows[order]
    cok = t.current_ok[order]
    dirs = t.direction[order] if t.direction is not None else None
    std = t.thrust_std_n[order] if t.thrust_std_n is not None else None
    ns = t.n_samples[order] if t.n_samples is not None else None
    vr = t.voltage_rows[order] if t.voltage_rows is not None else None
    n_thr, n_cur, n_rows, n_cok, n_std, n_ns, n_vr = [], [], [], [], [], [], []
    hyst = 0.0
    for s, c in zip(start, count):
        sl = slice(s, s + c)
        if c > 1:
            expected = dirs is not None and len(set(dirs[sl].tolist())) == c
            if expected:
                hyst = max(hyst, float(np.ptp(thr[sl])))
            else:
                t.issues.append(Issue("warning", int(rows[s]),
                                      f"pwm_us = {pwm[s]:g} appears {c} times (rows {', '.join(str(int(x)) for x in rows[sl])}, "
                                      f"thrust {', '.join(f'{x:.4g}' for x in thr[sl])} N): averaged"))
        n_thr.append(thr[sl].mean())
        okc = cok[sl]
        n_cur.append(cur[sl][okc].mean() if okc.any() else cur[sl].mean())
        n_cok.append(bool(okc.any()))
        n_rows.append(rows[s])
        if std is not None:
            n_std.append(float(np.sqrt(np.mean(std[sl] ** 2))))
        if ns is not None:
            n_ns.append(float(ns[sl].sum()))
        if vr is not None:
            n_vr.append(float(vr[sl].mean()))
    if hyst > 0:
        t.issues.append(Issue("note", None, f"up/down sweep hysteresis up to {hyst:.3g} N (rows averaged per PWM)"))
    return Table(t.source, t.voltage_v, uniq, np.asarray(n_thr), np.asarray(n_cur), np.asarray(n_rows),
                 np.asarray(n_cok), np.asarray(n_std) if std is not None else None, None, t.issues, t.comments,
                 np.asarray(n_ns) if ns is not None else None, np.asarray(n_vr) if vr is not None else None)


def _reorder(t: Table, o: np.ndarray) -> Table:
    return Table(t.source, t.voltage_v, t.pwm_us[o], t.thrust_n[o], t.current_a[o], t.rows[o], t.current_ok[o],
                 t.thrust_std_n[o] if t.thrust_std_n is not None else None,
                 t.direction[o] if t.direction is not None else None, t.issues, t.comments,
                 t.n_samples[o] if t.n_samples is not None else None,
                 t.voltage_rows[o] if t.voltage_rows is not None else None)


# --------------------------------------------------------------------------------------------
# monotone B-spline least squares
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MonotoneSpline:
    """Non-decreasing cubic spline y(x) on [0, 1] (x beyond is clamped)."""
    spline: BSpline

    def __call__(self, x) -> np.ndarray:
        return self.spline(np.clip(np.asarray(x, dtype=float), 0.0, 1.0))


def fit_monotone(x: np.ndarray, y: np.ndarray, n_interior: int, *, anchor_zero: bool,
                 min_slope: float = 0.0) -> tuple[MonotoneSpline, np.ndarray]:
    """Least-squares non-decreasing cubic B-spline through (x, y), x in [0, 1].

    ``anchor_zero``: y(0) = 0 exactly.  ``min_slope`` > 0 makes consecutive coefficients differ
    by at least that much (strict monotonicity).  Returns the spline and the residuals.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    k = 3
    inner = np.linspace(0.0, 1.0, n_interior + 2)[1:-1]
    t = np.concatenate([[0.0] * (k + 1), inner, [1.0] * (k + 1)])
    nc = len(t) - k - 1
    A = BSpline.design_matrix(np.clip(x, 0.0, 1.0), t, k).toarray()
    L = np.tril(np.ones((nc, nc)))          # c = L @ d
    M = A @ L
    if anchor_zero:
        M = M[:, 1:]                        # d_0 = c_0 = 0
        off = M @ np.full(nc - 1, min_slope)
        d, _ = nnls(M, y - off, maxiter=50 * nc)
        c = np.concatenate([[0.0], np.cumsum(d + min_slope)])
    else:
        off = M[:, 1:] @ np.full(nc - 1, min_slope)
        d, _ = nnls(M, y - off, maxiter=50 * nc)   # c_0 = d_0 >= 0 (a non-negative idle value)
        d[1:] += min_slope
        c = np.cumsum(d)
    s = MonotoneSpline(BSpline(t, c, k, extrapolate=False))
    return s, y - s(x)


# --------------------------------------------------------------------------------------------
# the thruster fit
# --------------------------------------------------------------------------------------------

@dataclass
class Branch:
    sign: int                 # +1 forward, -1 reverse
    edge_us: float            # deadband edge (thrust is zero between neutral and here)
    end_us: float             # far end of the range (pwm_max or pwm_min)
    thrust: MonotoneSpline    # |thrust| [N] vs x = |pwm - edge| / |end - edge|
    current: MonotoneSpline   # current [A] vs x
    max_thrust_n: float       # |thrust| at the far end
    efficient_top_n: float    # largest |thrust| inside the efficient range

    def x(self, pwm) -> np.ndarray:
        return np.clip((np.asarray(pwm, dtype=float) - self.edge_us) / (self.end_us - self.edge_us), 0.0, 1.0)


@dataclass
class FitResult:
    table: Table
    pwm_min_us: float
    pwm_neutral_us: float
    pwm_max_us: float
    fwd: Branch
    rev: Branch
    idle_current_a: float
    residual_n: np.ndarray            # data - fit, per table row (NaN for excluded rows)
    excluded_rows: list[int]
    issues: list[Issue]
    full_scale_n: float
    efficiency_tolerance: float
    supply_v0: float = 0.0         # supply model V = v0 - r * I, fitted to the rows' voltages
    supply_r_ohm: float = 0.0

    def supply_voltage_at(self, current_a) -> np.ndarray:
        """Supply voltage [V] at a current [A] (the bench supply sags with load)."""
        return self.supply_v0 - self.supply_r_ohm * np.asarray(current_a, dtype=float)

    @property
    def voltage_v(self) -> float:
        return self.table.voltage_v

    @property
    def deadband_us(self) -> tuple[float, float]:
        return (self.rev.edge_us, self.fwd.edge_us)

    def thrust_at(self, pwm_us) -> np.ndarray:
        """Fitted steady-state thrust [N] at PWM [us] (Figure 4's thrust curve)."""
        p = np.asarray(pwm_us, dtype=float)
        return np.where(p > self.fwd.edge_us, self.fwd.thrust(self.fwd.x(p)),
                        np.where(p < self.rev.edge_us, -self.rev.thrust(self.rev.x(p)), 0.0))

    def current_at(self, pwm_us) -> np.ndarray:
        """Fitted supply current [A] at PWM [us] (Figure 4's current curve)."""
        p = np.asarray(pwm_us, dtype=float)
        return np.where(p > self.fwd.edge_us, self.fwd.current(self.fwd.x(p)),
                        np.where(p < self.rev.edge_us, self.rev.current(self.rev.x(p)), self.idle_current_a))

    def efficiency_g_per_w(self, pwm_us) -> np.ndarray:
        """Thrust per watt [g/W] of the fit (NaN where the current is below 0.5 A)."""
        i = self.current_at(pwm_us)
        f = np.abs(self.thrust_at(pwm_us))
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(i > 0.5, f / KGF_N * 1000.0 / (self.supply_voltage_at(i) * i), np.nan)

    @property
    def rms_n(self) -> float:
        r = self.residual_n[np.isfinite(self.residual_n)]
        return float(np.sqrt(np.mean(r ** 2)))

    @property
    def rms_pct_fs(self) -> float:
        return 100.0 * self.rms_n / self.full_scale_n

    @property
    def max_abs_err_n(self) -> float:
        return float(np.nanmax(np.abs(self.residual_n)))

    @property
    def efficient_range_n(self) -> tuple[float, float]:
        return (-self.rev.efficient_top_n, self.fwd.efficient_top_n)

    def efficient_pwm_us(self) -> tuple[float, float]:
        """PWM band of the efficient range."""
        g = np.linspace(self.pwm_min_us, self.pwm_max_us, 4001)
        f = self.thrust_at(g)
        lo, hi = self.efficient_range_n
        inside = g[(f >= lo - 1e-9) & (f <= hi + 1e-9)]
        return float(inside.min()), float(inside.max())

    def summary(self) -> dict:
        lo, hi = self.efficient_range_n
        return {"source": self.table.source, "voltage_v": self.voltage_v, "points": int(len(self.table.pwm_us)),
                "deadband_us": [round(v, 1) for v in self.deadband_us],
                "thrust_range_n": [round(-self.rev.max_thrust_n, 3), round(self.fwd.max_thrust_n, 3)],
                "full_scale_n": round(self.full_scale_n, 3),
                "fit_rms_n": round(self.rms_n, 4), "fit_rms_pct_fs": round(self.rms_pct_fs, 3),
                "fit_max_abs_err_n": round(self.max_abs_err_n, 4),
                "efficient_range_n": [round(lo, 2), round(hi, 2)],
                "largest_efficient_thrust_n": round(max(-lo, hi), 2),
                "efficient_pwm_us": [round(v, 1) for v in self.efficient_pwm_us()],
                "excluded_rows": self.excluded_rows}


def _n_interior(m: int) -> int:
    return int(np.clip(m // 8, 1, 8))


# the fit's worst point must stay inside this fraction of full scale (the RMS alone can hide a
# knee the spline cuts: 1.2 % of full scale at 1892 us on the T200 12 V table with 8 knots)
WORST_POINT_FS = 0.008


def _fit_branch_thrust(pwm, thr_abs, inside_pwm, edge_lo, edge_hi, end, step=1.0, n_int=None):
    """Search the deadband edge (1 us grid) and fit the branch; returns (edge, spline, sse)."""
    best = None
    n_int = _n_interior(len(pwm)) if n_int is None else n_int
    fmax = max(float(thr_abs.max()), 1e-9)
    cands = np.arange(edge_lo, edge_hi + 0.5 * step, step) if edge_hi > edge_lo else np.array([edge_lo])
    for e in cands:
        span = end - e
        out = (pwm - e) / span > 0
        if out.sum() < 3:
            continue
        x = (pwm[out] - e) / span
        s, r = fit_monotone(x, thr_abs[out], n_int, anchor_zero=True, min_slope=1e-6 * fmax)
        sse = float(np.sum(r ** 2) + np.sum(thr_abs[~out] ** 2) + np.sum(inside_pwm ** 2))
        if best is None or sse < best[2]:
            best = (float(e), s, sse)
    if best is None:
        raise TableError("fewer than 3 points outside the deadband")
    return best


def fit_thruster(table: Table, *, pwm_min_us: float = 1100.0, pwm_neutral_us: float = 1500.0,
                 pwm_max_us: float = 1900.0, efficiency_tolerance: float = 0.10,
                 outlier_sigma: float = 6.0, outlier_pct_fs: float = 2.0) -> FitResult:
    """Fit PWM -> thrust (deadband, forward and reverse branches), thrust -> current, efficiency."""
    issues = list(table.issues)
    pwm, thr = table.pwm_us, table.thrust_n
    src = table.source
    if len(pwm) < 8:
        raise TableError(f"{src}: {len(pwm)} points at {table.voltage_v:g} V; need at least 8")
    fs = float(np.max(np.abs(thr)))
    use = np.ones(len(pwm), dtype=bool)
    for side, m, sgn in (("forward", pwm > pwm_neutral_us, 1), ("reverse", pwm < pwm_neutral_us, -1)):
        if m.sum() < 4:
            raise TableError(f"{src}: only {int(m.sum())} points on the {side} side of neutral "
                             f"({pwm_neutral_us:g} us); a sweep must cover both directions")
        far = m & (np.abs(pwm - pwm_neutral_us) >= 0.5 * np.abs(pwm[m] - pwm_neutral_us).max())
        if np.median(thr[far]) * sgn <= 0:
            k = int(np.nonzero(far)[0][0])
            raise TableError(f"{src}: row {table.rows[k]}: {side} thrust has the wrong sign (median "
                             f"{np.median(thr[far]):+.3g} N {'above' if sgn > 0 else 'below'} neutral): the "
                             "thruster is mounted reversed or the load cell's sign is flipped (use --reverse)")
        wrong = m & (thr * sgn < -0.05 * fs)
        for k in np.nonzero(wrong)[0]:
            issues.append(Issue("warning", int(table.rows[k]), f"thrust {thr[k]:+.4g} N has the wrong sign for "
                                f"pwm_us = {pwm[k]:g}; excluded"))
            use[k] = False

    # noise of a zero reading: a sweep says it (std / sqrt(n) of the rows nearest neutral); a table
    # without it uses the spread of the rows within 10 us of neutral (0 for exact-zero tables)
    near = np.argsort(np.abs(pwm - pwm_neutral_us))[:3]
    if table.thrust_std_n is not None and table.n_samples is not None:
        zero_tol = 4.0 * float(np.median(table.thrust_std_n[near] / np.sqrt(np.maximum(table.n_samples[near], 1))))
    else:
        close = np.abs(pwm - pwm_neutral_us) <= 10.0
        zero_tol = 4.0 * float(np.std(thr[close])) if close.sum() >= 2 else 0.0
    zero_tol = max(zero_tol, 1e-9 * fs)

    def do_fit(use):
        branches = {}
        resid = np.full(len(pwm), np.nan)
        for sgn in (1, -1):
            m = use & ((pwm > pwm_neutral_us) if sgn > 0 else (pwm < pwm_neutral_us))
            p, f = pwm[m], thr[m] * sgn
            # points at neutral are inside any deadband
            at_neu = thr[use & (pwm == pwm_neutral_us)]
            end = pwm_max_us if sgn > 0 else pwm_min_us
            d = np.abs(p - pwm_neutral_us)
            fm = max(float(np.abs(f).max()), 1e-9)
            # the edge lies before the first row that is clearly not zero
            first = d[f > max(zero_tol, 0.001 * fm)].min() if np.any(f > max(zero_tol, 0.001 * fm)) else d.max()
            step = np.median(np.diff(np.unique(d))) if len(d) > 1 else 10.0
            hi = min(first, abs(end - pwm_neutral_us) * 0.6)
            # the edge lies beyond the rows that read zero (within noise) contiguously from neutral
            o = np.argsort(d)
            lo = 0.0
            for k in o:
                if abs(f[k]) > zero_tol or d[k] >= hi:
                    break
                lo = float(d[k])
            # search in |pwm - neutral|: coarse then fine (0.5 us) around the best
            span = abs(end - pwm_neutral_us)
            e0, _, _ = _fit_branch_thrust(d, f, at_neu, lo, hi, span, step=max(0.5, step / 2))
            # knots: the fewest that keep the worst point inside WORST_POINT_FS of full scale (data
            # that is not monotone or noisier than that keeps the most, at most one per 3 rows)
            n0 = _n_interior(len(d))
            n_max = max(n0, min(len(d) // 3, 40))
            target = WORST_POINT_FS * fs
            n_best, worst_best = n0, np.inf
            for n in range(n0, n_max + 1):
                _, s_n, _ = _fit_branch_thrust(d, f, at_neu, e0, e0, span, step=0.5, n_int=n)
                out_n = d > e0
                w = float(np.max(np.abs(f[out_n] - s_n(np.clip((d[out_n] - e0) / (span - e0), 0.0, 1.0))))) \
                    if out_n.any() else 0.0
                if w < worst_best - 1e-12:
                    n_best, worst_best = n, w
                if w <= target:
                    break
            ed, spl, _ = _fit_branch_thrust(d, f, at_neu, max(lo, e0 - step), min(hi, e0 + step),
                                            span, step=0.5, n_int=n_best)
            edge = pwm_neutral_us + sgn * ed
            x = np.clip((d - ed) / (abs(end - pwm_neutral_us) - ed), 0.0, 1.0)
            resid[m] = (f - spl(x)) * sgn
            branches[sgn] = (edge, end, spl, m)
        in_db = use & (pwm >= branches[-1][0]) & (pwm <= branches[1][0])
        resid[in_db] = thr[in_db]
        return branches, resid

    branches, resid = do_fit(use)
    excluded: list[int] = [int(table.rows[k]) for k in np.nonzero(~use)[0]]
    r = resid[use]
    sigma = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    lim = max(outlier_sigma * sigma, outlier_pct_fs / 100.0 * fs)
    out = use & (np.abs(np.nan_to_num(resid)) > lim)
    if out.any():
        for k in np.nonzero(out)[0]:
            issues.append(Issue("warning", int(table.rows[k]), f"outlier: thrust {thr[k]:.4g} N at pwm_us = {pwm[k]:g} "
                                f"is {resid[k]:+.3g} N off the fit (limit {lim:.3g} N); excluded"))
            excluded.append(int(table.rows[k]))
        use = use & ~out
        branches, resid = do_fit(use)
        r = resid[use]
        sigma = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    # non-monotone data (warn; the fit is monotone anyway)
    tol = max(3.0 * sigma, 0.002 * fs)
    for sgn in (1, -1):
        m = np.nonzero(use & ((pwm > pwm_neutral_us) if sgn > 0 else (pwm < pwm_neutral_us)))[0]
        seq = m if sgn > 0 else m[::-1]
        run = -np.inf
        for k in seq:
            v = thr[k] * sgn
            if v < run - tol:
                issues.append(Issue("warning", int(table.rows[k]), f"non-monotone: |thrust| {abs(thr[k]):.4g} N at "
                                    f"pwm_us = {pwm[k]:g} is below {run:.4g} N reached closer to neutral "
                                    "(the monotone fit goes through the trend)"))
            run = max(run, v)
    if table.thrust_std_n is not None:
        std = table.thrust_std_n
        lim_s = max(5.0 * float(np.median(std)), 0.02 * fs)
        for k in np.nonzero(std > lim_s)[0]:
            issues.append(Issue("warning", int(table.rows[k]), f"noisy: thrust std {std[k]:.3g} N at pwm_us = {pwm[k]:g} "
                                f"(limit {lim_s:.3g} N)"))
    rms = float(np.sqrt(np.nanmean(resid[use] ** 2)))
    if rms > 0.01 * fs:
        issues.append(Issue("warning", None, f"fit RMS {rms:.3g} N is {100 * rms / fs:.2f} % of full scale "
                            f"({fs:.3g} N): noisy data or too few points"))
    # current
    cur = table.current_a
    okc = use & table.current_ok
    db = okc & (pwm >= branches[-1][0]) & (pwm <= branches[1][0])
    idle = float(np.median(cur[db])) if db.any() else 0.0
    out_br = {}
    for sgn in (1, -1):
        edge, end, spl, _ = branches[sgn]
        m = okc & ((pwm > edge) if sgn > 0 else (pwm < edge))
        x = (pwm[m] - edge) / (end - edge)
        if m.sum() >= 3:
            cspl, _ = fit_monotone(x, cur[m], _n_interior(int(m.sum())), anchor_zero=False)
        else:
            raise TableError(f"{src}: fewer than 3 usable current readings on the {'forward' if sgn > 0 else 'reverse'} side")
        out_br[sgn] = Branch(sgn, edge, end, spl, cspl, float(spl(1.0)), float(spl(1.0)))
    v0, r_ohm = table.voltage_v, 0.0
    if table.voltage_rows is not None and okc.sum() >= 4 and np.ptp(cur[okc]) > 0:
        A = np.column_stack([np.ones(int(okc.sum())), -cur[okc]])
        (v0, r_ohm), *_ = np.linalg.lstsq(A, table.voltage_rows[okc], rcond=None)
        if not (r_ohm >= 0 and v0 > 0):          # a supply does not rise with load: keep it constant
            v0, r_ohm = table.voltage_v, 0.0
    fit = FitResult(table, pwm_min_us, pwm_neutral_us, pwm_max_us, out_br[1], out_br[-1], idle,
                    np.where(use, resid, np.nan), sorted(set(excluded)), issues, fs, efficiency_tolerance,
                    float(v0), float(r_ohm))
    for br in (fit.fwd, fit.rev):
        br.efficient_top_n = _efficient_top(br, fit.supply_voltage_at, efficiency_tolerance)
    return fit


def _efficient_top(br: Branch, volt, tol: float) -> float:
    """Largest |thrust| of the efficient range (module docstring: propeller-law efficiency test).
    ``volt(current)`` is the supply voltage under load."""
    x = np.linspace(0.0, 1.0, 801)
    f = br.thrust(x)
    i = br.current(x)
    p = volt(i) * i
    ok = i > 0.5
    fmax = float(f.max())
    mid = ok & (f >= 0.2 * fmax) & (f <= 0.7 * fmax)
    if mid.sum() < 5:
        return fmax
    k = float(np.median(f[mid] / p[mid] * np.sqrt(f[mid])))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(ok, f / p * np.sqrt(f) / k, np.inf)
    bad = (f >= 0.2 * fmax) & (ratio < 1.0 - tol)
    if not bad.any():
        return fmax
    j = int(np.argmax(bad))
    return float(f[max(j - 1, 0)])


# --------------------------------------------------------------------------------------------
# the vehicle's table
# --------------------------------------------------------------------------------------------

DEADBAND_STEP_N = 1e-3   # thrust of the deadband edge points in the written table (keeps it strictly increasing)


def calibration_table(fit: FitResult, *, tol_pct_fs: float = 0.02, rel_tol: float = 0.001,
                      coarse_us: float = 20.0) -> dict:
    """Sample the fit into the piecewise-linear table ``liva_fsw.core.thruster`` loads.

    PWM points start every ``coarse_us`` and are halved where linear interpolation would stray more
    than ``tol_pct_fs`` % of full scale, or ``rel_tol`` of the thrust itself, from the spline.  The deadband is written as three points:
    (rev edge, -1 mN), (neutral, 0), (fwd edge, +1 mN), so thrust stays strictly increasing and a
    zero demand maps to neutral.
    """
    tol = tol_pct_fs / 100.0 * fit.full_scale_n
    pts: list[float] = []
    for lo, hi in ((fit.pwm_min_us, fit.rev.edge_us), (fit.fwd.edge_us, fit.pwm_max_us)):
        n = max(1, int(math.ceil((hi - lo) / coarse_us)))
        grid = list(np.linspace(lo, hi, n + 1))
        i = 0
        while i < len(grid) - 1:
            a, b = grid[i], grid[i + 1]
            mid = 0.5 * (a + b)
            fa, fb, fm = fit.thrust_at([a, b, mid])
            lim = max(min(tol, rel_tol * abs(fm)), 1e-5 * fit.full_scale_n)
            if abs(0.5 * (fa + fb) - fm) > lim and b - a > 0.5:
                grid.insert(i + 1, mid)
            else:
                i += 1
        pts.extend(grid)
    pwm = np.array(sorted(set(round(p, 2) for p in pts) | {fit.pwm_neutral_us}))
    thr = fit.thrust_at(pwm)
    thr[pwm == round(fit.rev.edge_us, 2)] = -DEADBAND_STEP_N
    thr[pwm == round(fit.fwd.edge_us, 2)] = DEADBAND_STEP_N
    thr[pwm == fit.pwm_neutral_us] = 0.0
    # the deadband interior collapses to the neutral point
    keep = (pwm <= round(fit.rev.edge_us, 2)) | (pwm >= round(fit.fwd.edge_us, 2)) | (pwm == fit.pwm_neutral_us)
    pwm, thr = pwm[keep], thr[keep]
    for k in range(1, len(thr)):          # guard: strictly increasing (the fit already is)
        if thr[k] <= thr[k - 1]:
            thr[k] = thr[k - 1] + 1e-6
    cur = np.maximum(fit.current_at(pwm), 0.0)
    return {"pwm_us": pwm, "thrust_n": thr, "current_a": cur}


def round_trip_error(fit: FitResult, table: dict, n: int = 4001) -> dict:
    """thrust -> PWM (the table's inverse: ``ThrusterModel.force_to_pwm`` itself, the map the
    pipeline flies) -> thrust (the continuous fit), over the thrust range outside the deadband.
    Errors in N and % of full scale."""
    from liva_fsw.core.thruster import ThrusterModel, ThrusterTable
    tab = ThrusterTable(*(np.asarray(table[k], dtype=float) for k in ("pwm_us", "thrust_n", "current_a")))
    tm = ThrusterModel(("T",), (tab,), fit.pwm_min_us, fit.pwm_neutral_us, fit.pwm_max_us, fit.voltage_v,
                       fit.table.source)
    out = {}
    for sgn, br in ((1, fit.fwd), (-1, fit.rev)):
        f = sgn * np.linspace(0.01 * br.max_thrust_n, br.max_thrust_n, n)
        p = np.array([tm.force_to_pwm(f[k:k + 1])[0] for k in range(n)])
        f2 = fit.thrust_at(p)
        e = np.abs(f2 - f)
        out["forward" if sgn > 0 else "reverse"] = {
            "max_err_n": float(e.max()), "max_err_pct_fs": float(100 * e.max() / fit.full_scale_n),
            "max_err_pct_of_demand_above_1pct_fs": float(100 * np.max(e / np.abs(f)))}
    return out


# --------------------------------------------------------------------------------------------
# the calibration file and Figure 4
# --------------------------------------------------------------------------------------------

def _rounded(a, nd: int) -> list[float]:
    """The numbers of ``a`` to ``nd`` decimals, as the file keeps them."""
    return [float(f"{v:.{nd}f}") for v in a]


def _toward_zero(v, nd: int = 2) -> list[float]:
    """Round toward zero (a written efficient range never pokes outside the written table)."""
    return [math.copysign(math.floor(abs(x) * 10 ** nd) / 10 ** nd, x) for x in v]


def write_calibration(path: str | Path, fits: list, groups: list[tuple[str, ...]], tables: list[dict],
                      command: str, pwm_range: tuple[float, float, float]) -> None:
    """Write the thruster calibration file (format: ``liva_fsw.core.thruster`` docstring)."""
    pmin, pneu, pmax = pwm_range
    volts = sorted({f.voltage_v for f in fits})
    header = "\n".join([
        "Thruster calibration (the role of the paper's Figure 4), made by the bench tool:",
        f"  {command}",
        f"on {datetime.now(timezone.utc).isoformat(timespec='seconds')}.  Per table: the monotone fit",
        "sampled where linear interpolation stays within 0.02 % of full scale; the deadband is the",
        "three points (edge, -1 mN), (neutral, 0), (edge, +1 mN).  See docs/thrusters.md.",
        *[f"input {Path(f.table.source).name}: {c}" for f in fits for c in f.table.comments]])

    def g(v) -> float:                  # the PWM range and voltages to 6 significant digits
        return float(f"{v:g}")
    text = toml_text({"calibration": {
        "source": "; ".join(sorted({f.table.source for f in fits})), "supply_voltage_v": g(volts[0]),
        "pwm_min_us": g(pmin), "pwm_neutral_us": g(pneu), "pwm_max_us": g(pmax), "made_by": command}}, header)
    for fit, names, tab in zip(fits, groups, tables):
        s = fit.summary()
        text += "\n" + toml_text({"table": [{
            "thrusters": list(names), "source": fit.table.source, "supply_voltage_v": g(fit.voltage_v),
            "deadband_us": _rounded(s["deadband_us"], 1),
            "efficient_thrust_n": _rounded(_toward_zero(fit.efficient_range_n), 2),
            "fit_rms_n": round(float(s["fit_rms_n"]), 4), "fit_rms_pct_fs": round(float(s["fit_rms_pct_fs"]), 3),
            "pwm_us": _rounded(tab["pwm_us"], 2), "thrust_n": _rounded(tab["thrust_n"], 4),
            "current_a": _rounded(tab["current_a"], 3)}]},
            "efficient_thrust_n (reverse, forward) [N]: see docs/thrusters.md")
    kept = _kept_dynamics(path, [n for g in groups for n in g])
    if kept:
        text += "\n" + toml_text({"dynamics": kept}, "Thruster dynamics kept from the file this one replaced "
                                  "(`liva-fsw calib thrusters step`, docs/thrusters.md)")
    Path(path).write_text(text)


def _kept_dynamics(path, names) -> list:
    """The ``[[dynamics]]`` entries of an existing calibration file at ``path`` for thrusters that
    the new file describes too: a new PWM table does not throw away a measured step response."""
    p = Path(path)
    if not p.exists():
        return []
    try:
        import tomllib
        doc = tomllib.loads(p.read_text())
    except (OSError, ValueError):
        return []
    out = []
    for d in doc.get("dynamics", []) if isinstance(doc.get("dynamics"), list) else []:
        keep = [n for n in d.get("thrusters", []) if n in names]
        if keep:
            out.append(dict(d, thrusters=keep))
    return out


def plot_figure4(fit, path: str | Path, title: str = "") -> None:
    """Figure 4: thrust and current against PWM (and duty %), data, fit, efficient range, deadband."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = fit.table
    g = np.linspace(fit.pwm_min_us, fit.pwm_max_us, 801)
    fig, ax = plt.subplots(figsize=(9, 5.5), dpi=110)
    ax2 = ax.twinx()
    lo, hi = fit.efficient_pwm_us()
    ax.axvspan(lo, hi, color="tab:green", alpha=0.08, label="efficient range")
    ax.axvspan(*fit.deadband_us, color="0.5", alpha=0.25, label="deadband")
    ax.plot(t.pwm_us, t.thrust_n, ".", color="tab:blue", ms=4, label="thrust (data)")
    ax.plot(g, fit.thrust_at(g), "-", color="tab:blue", lw=1.4, label="thrust (fit)")
    ax2.plot(t.pwm_us, t.current_a, ".", color="tab:red", ms=3, label="current (data)")
    ax2.plot(g, fit.current_at(g), "-", color="tab:red", lw=1.2, label="current (fit)")
    elo, ehi = fit.efficient_range_n
    for f in (elo, ehi):
        ax.axhline(f, color="tab:green", ls=":", lw=1)
    ax.set_xlabel("PWM [us]")
    ax.set_ylabel("thrust [N]", color="tab:blue")
    ax2.set_ylabel("current [A]", color="tab:red")
    top = ax.secondary_xaxis("top", functions=(lambda p: duty_from_pwm(p, fit.pwm_min_us, fit.pwm_neutral_us, fit.pwm_max_us),
                                                lambda d: np.where(d >= 0, fit.pwm_neutral_us + d / 100 * (fit.pwm_max_us - fit.pwm_neutral_us),
                                                                   fit.pwm_neutral_us + d / 100 * (fit.pwm_neutral_us - fit.pwm_min_us))))
    top.set_xlabel("duty cycle [%]")
    ax.grid(alpha=0.3)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    ax.set_title(title or f"{Path(t.source).name} at {fit.voltage_v:g} V: fit RMS {fit.rms_pct_fs:.2f} % FS, "
                 f"efficient range {elo:.1f}..{ehi:.1f} N")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
