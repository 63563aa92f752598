"""Thruster bench and fit (issue 11, "Thruster bench and CLI", "Thruster fit").

* The README's bench sequence on the shipped simulated thruster: its full reverse draws 34.2 A,
  the old default limit was 30 A, so the first sweep a newcomer ran ended "sweep ABORTED:
  over-current: 30.06 A > 30 A".  The limit now comes from the thruster under test (the bench
  file's ``rated_current_a``, 40 A), else 30 A.  Tested: the README's commands with only the
  timing compressed (and no --max-current-a) complete; the README's plan stays under the limit by
  more than the sensor noise; the over-current abort still fires below the draw; a rating below
  the table's own draw is refused.
* A maker's table with both ``thrust_kgf`` and ``thrust_lbf``: accepted, the measured column (the
  more precise one, of which the other is the rounded conversion) is used and named; columns that
  disagree are an error.  (Old: refused, "both give thrust".)
* The fit's worst point is inside 1 % of full scale on every published T200 table, not only its
  RMS (old: 1.26 % at 10 V, 1.22 % at 12 V, 1.21 % at 18 V).
"""
from __future__ import annotations

import argparse
import csv

import numpy as np
import pytest

from liva_fsw.app.cli import calib as calib_cli
from liva_fsw.calib.sweep import sweep_plan
from liva_fsw.calib.thruster_fit import TableError, fit_thruster, read_table
from liva_fsw.core.config import ConfigError, data_path
from liva_fsw.sim.thruster_bench import SimBenchThrusterOutput, load_bench_spec

FAST = ["--driver-opt", "sample_rate_hz=400", "--driver-opt", "time_constant_s=0.01"]
TIMING = ["--step", "40", "--settle-s", "0.05", "--average-s", "0.1", "--ramp-us-per-s", "20000", "--silence-s", "5"]


def calib(*argv) -> int:
    p = argparse.ArgumentParser()
    calib_cli.register(p.add_subparsers())
    a = p.parse_args(["calib", "thrusters", *argv])
    return a.func(a)


@pytest.mark.e2e
def test_readme_bench_sequence_with_the_default_current_limit(tmp_path, capsys):
    lc, sweep, cal = tmp_path / "loadcell.toml", tmp_path / "sweep.csv", tmp_path / "thrusters.toml"
    assert calib("loadcell", *FAST, "--known-mass-kg", "2", "--l1-m", "0.3", "--l2-m", "0.15", "-o", str(lc)) == 0
    # the README's sweep, timing compressed; the current limit left at its default
    assert calib("sweep", *FAST, "--loadcell", str(lc), *TIMING, "--quiet", "-o", str(sweep)) == 0
    err = capsys.readouterr().err
    assert "over-current limit 40 A (the thruster's rated current)" in err and "ABORTED" not in err
    rows = list(csv.DictReader(x for x in sweep.read_text().splitlines() if not x.startswith("#")))
    assert max(float(r["current_a"]) for r in rows) > 30.0          # it does draw more than the old limit
    assert calib("fit", str(sweep), "-o", str(cal)) == 0


def test_readme_plan_stays_under_the_limit():
    spec = load_bench_spec()
    plan = [p for p, _ in sweep_plan(1100, 1900, 20, 1500)]          # the README's defaults
    worst = float(np.max(spec.current_at(np.array(plan))))
    assert worst + 6 * spec.current_noise_a < spec.rated_current_a
    assert SimBenchThrusterOutput({}).rated_current_a == spec.rated_current_a == 40.0


@pytest.mark.e2e
def test_over_current_abort_still_fires(tmp_path, capsys):
    lc = tmp_path / "lc.toml"
    assert calib("loadcell", *FAST, "--known-mass-kg", "2", "-o", str(lc)) == 0
    rc = calib("sweep", *FAST, "--loadcell", str(lc), *TIMING, "--max-current-a", "20", "--quiet",
               "-o", str(tmp_path / "s.csv"))
    assert rc == 3 and "over-current" in capsys.readouterr().err


@pytest.mark.e2e
@pytest.mark.realtime
def test_step_mode_full_reverse_with_the_default_current_limit(tmp_path, capsys):
    """`calib thrusters step` (added after the sweep's fix) had its own 30 A default: a step to full
    reverse on the shipped simulated thruster (34.2 A) ended "step ABORTED: over-current".  Its
    default is now the sweep's: the thruster's rated current (40 A), else 30 A."""
    lc = tmp_path / "lc.toml"
    opts = ["--driver-opt", "sample_rate_hz=400"]
    assert calib("loadcell", *opts, "--known-mass-kg", "2", "--samples", "60", "-o", str(lc)) == 0
    capsys.readouterr()
    code = calib("step", *opts, "--loadcell", str(lc), "--steps", "1500:1100,1100:1500", "--pre-s", "0.3",
                 "--hold-s", "0.6", "--silence-s", "5", "--raw", str(tmp_path / "raw.csv"),
                 "--calibration", str(tmp_path / "cal.toml"), "--quiet")
    err = capsys.readouterr().err
    assert "over-current limit 40 A (the thruster's rated current)" in err
    assert code != 3 and "ABORTED" not in err, err[-800:]
    rows = list(csv.DictReader((tmp_path / "raw.csv").read_text().splitlines()))
    assert max(float(r["current_a"]) for r in rows) > 30.0       # it drew more than the old limit


def test_rating_below_the_draw_refused(tmp_path):
    text = data_path("sim_bench_thruster.toml").read_text().replace("rated_current_a = 40.0", "rated_current_a = 30.0")
    (tmp_path / "b.toml").write_text(text)
    with pytest.raises(ConfigError, match=r"thruster\.rated_current_a = 30\.0: at least the table's largest current"):
        load_bench_spec(tmp_path / "b.toml")


def two_columns(tmp_path, *, measured: str, disagree: bool = False):
    """The T200 12 V table with thrust in kgf and lbf: one column as published, the other its
    conversion rounded to 3 decimals."""
    rows = list(csv.reader(data_path("t200", "t200_12v.csv").read_text().splitlines()))
    hdr = rows[0]
    k = hdr.index("thrust_kgf")
    out = [["pwm_us", "thrust_kgf", "thrust_lbf"] + hdr[k + 1:]]
    for i, r in enumerate(rows[1:]):
        kgf = float(r[k])
        lbf = kgf * 2.2046226218487757
        if measured == "kgf":
            a, b = r[k], f"{lbf:.3f}"
        else:
            a, b = f"{kgf:.3f}", f"{lbf:.6f}"
        if disagree and i == 50:
            b = str(float(b) + 0.5)
        out.append([r[0], a, b] + r[k + 1:])
    p = tmp_path / f"both_{measured}.csv"
    with open(p, "w", newline="") as fh:
        csv.writer(fh).writerows(out)
    return p


@pytest.mark.parametrize("measured,col", [("kgf", "thrust_kgf"), ("lbf", "thrust_lbf")])
def test_table_with_kgf_and_lbf(tmp_path, measured, col):
    t = read_table(two_columns(tmp_path, measured=measured))[0]
    notes = [str(i) for i in t.issues if "thrust from" in str(i)]
    assert notes and f"thrust from '{col}' (the measured column" in notes[0], notes
    ref = read_table(data_path("t200", "t200_12v.csv"))[0]
    assert np.max(np.abs(t.thrust_n - ref.thrust_n)) < (2e-6 if measured == "kgf" else 0.006)


def test_table_with_disagreeing_thrust_columns(tmp_path):
    with pytest.raises(TableError, match=r"row 52: thrust columns 'thrust_kgf' and 'thrust_lbf' disagree"):
        read_table(two_columns(tmp_path, measured="kgf", disagree=True))


@pytest.mark.parametrize("volts", [10, 12, 14, 16, 18, 20])
def test_fit_worst_point_inside_one_percent(volts):
    fit = fit_thruster(read_table(data_path("t200", f"t200_{volts}v.csv"))[0])
    worst = 100.0 * fit.max_abs_err_n / fit.full_scale_n
    assert worst < 1.0, worst
    assert fit.rms_pct_fs < 0.3
