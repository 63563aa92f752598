"""End to end through the CLI: load-cell scale -> sweep over the pty -> fit -> the vehicle's loader.

Time-compressed (short settle/average windows, a fast simulated thruster) so a whole sweep takes
seconds; the figures of a full-length sweep are in docs/thrusters.md.
"""
import argparse
import csv

import numpy as np
import pytest

from liva_fsw.app.cli import calib as calib_cli
from liva_fsw.core.config import data_path
from liva_fsw.sim.thruster_bench import load_bench_spec
from liva_fsw.core.thruster import load_thruster_model

FAST = ["--driver-opt", "sample_rate_hz=400", "--driver-opt", "time_constant_s=0.01", "--driver-opt", "dead_time_s=0",
        "--driver-opt", "slew_limit_n_per_s=1e6"]


def calib(*argv) -> int:
    p = argparse.ArgumentParser()
    calib_cli.register(p.add_subparsers())
    a = p.parse_args(["calib", "thrusters", *argv])
    return a.func(a)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    lc, sweep, cal, png = d / "lc.toml", d / "sweep.csv", d / "cal.toml", d / "fig4.png"
    assert calib("loadcell", *FAST, "--known-mass-kg", "2", "--samples", "100", "--l1-m", "0.3", "--l2-m", "0.15",
                 "-o", str(lc)) == 0
    assert calib("sweep", *FAST, "--loadcell", str(lc), "--step", "40", "--settle-s", "0.05", "--average-s", "0.1",
                 "--ramp-us-per-s", "20000", "--max-current-a", "40", "--quiet", "-o", str(sweep),
                 # not a silence test (test_thruster_bench.py has those): a stalled simulator thread on a loaded CI
                 # machine must not abort this sweep
                 "--silence-s", "5") == 0
    assert calib("fit", str(sweep), "-o", str(cal), "--plot", str(png), "--json", str(d / "rep.json")) == 0
    return d, lc, sweep, cal, png


@pytest.mark.e2e
def test_sweep_files(made):
    d, lc, sweep, cal, png = made
    rows = list(csv.DictReader(x for x in sweep.read_text().splitlines() if not x.startswith("#")))
    assert len(rows) == 40 and {r["direction"] for r in rows} == {"-1", "1"}
    assert all(int(r["n_samples"]) >= 3 for r in rows)
    raw = (d / "sweep_raw.csv").read_text().splitlines()
    assert raw[0].startswith("t_s,pwm_us,step,direction,phase") and len(raw) > 40 * 20
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.e2e
def test_fit_recovers_the_simulated_thruster(made):
    _, _, _, cal, _ = made
    spec = load_bench_spec()
    m = load_thruster_model(cal, ("T1", "T2", "T3", "T4", "T5", "T6"))
    p = np.linspace(1100, 1900, 801)
    outside = (p < 1465) | (p > 1535)
    err = np.array([m.pwm_to_force(np.full(6, x))[3] for x in p]) - spec.thrust_at(p)
    fs = np.max(np.abs(spec.thrust_n))
    assert np.max(np.abs(err[outside])) <= 0.02 * fs        # full-length sweep: 0.45 % (docs/thrusters.md)
    db = m.tables[0].deadband_us
    assert 1455 <= db[0] <= 1480 and 1520 <= db[1] <= 1545   # true 1470..1530 us; this sweep steps 40 us
    rev, fwd = m.efficient_thrust()
    assert 35 <= rev[0] <= 43 and 37 <= fwd[0] <= 43         # "about 40 N"
    assert "liva-fsw calib thrusters fit" in cal.read_text().splitlines()[1]


@pytest.mark.e2e
def test_cli_over_current_exit_code(tmp_path, made, capsys):
    _, lc, _, _, _ = made
    rc = calib("sweep", *FAST, "--loadcell", str(lc), "--step", "100", "--settle-s", "0.03", "--average-s", "0.05",
               "--ramp-us-per-s", "20000", "--max-current-a", "3", "--quiet", "-o", str(tmp_path / "s.csv"),
               "--silence-s", "5")
    assert rc == 3
    assert "current" in capsys.readouterr().err.lower()     # aborted for over-current, not silence
    assert (tmp_path / "s.csv").exists()


def test_cli_fit_errors_are_clean(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("pwm_us,thrust_n,voltage_v\n1500,0,16\n")
    assert calib("fit", str(bad), "-o", str(tmp_path / "x.toml")) == 2
    assert "missing column(s) current" in capsys.readouterr().err
    assert not (tmp_path / "x.toml").exists()
    assert calib("fit", str(data_path("t200", "t200_all_voltages.csv")), "-o", str(tmp_path / "y.toml")) == 2
    assert "choose the one the vehicle runs at with --voltage" in capsys.readouterr().err
    assert calib("fit", str(data_path("t200", "t200_14v.csv")), "--strict", "-o", str(tmp_path / "z.toml")) == 1
    assert not (tmp_path / "z.toml").exists()


@pytest.mark.e2e
def test_cli_bench_errors_are_clean(tmp_path, capsys):
    rc = calib("sweep", *FAST, "--port", str(tmp_path / "no-such-tty"), "--quiet", "-o", str(tmp_path / "s.csv"))
    assert rc == 2
    assert "cannot open" in capsys.readouterr().err
    rc = calib("sweep", "--driver", "no-such-driver", "-o", str(tmp_path / "s.csv"))
    assert rc == 2
    assert "no thrusters driver named 'no-such-driver'" in capsys.readouterr().err
    # raw counts and no load-cell scale: refuses to sweep rather than invent forces
    rc = calib("sweep", *FAST, "--step", "100", "--settle-s", "0.03", "--average-s", "0.05", "--quiet",
               "-o", str(tmp_path / "s.csv"))
    assert rc == 3
    assert "not scaled" in capsys.readouterr().err


def test_cli_per_thruster_tables(tmp_path):
    out = tmp_path / "two.toml"
    assert calib("fit", str(data_path("t200", "t200_14v.csv")), str(data_path("t200", "t200_16v.csv")),
                 "--thrusters", "T1,T2,T3", "--thrusters", "T4,T5,T6", "-o", str(out)) == 0
    m = load_thruster_model(out, ("T1", "T2", "T3", "T4", "T5", "T6"))
    rev, fwd = m.max_thrust()
    assert fwd[0] == fwd[2] and fwd[3] == fwd[5] and fwd[3] > fwd[0] + 5      # 16 V pushes harder than 14 V
    assert m.tables[0].supply_voltage_v == 14 and m.tables[3].supply_voltage_v == 16
    assert calib("fit", str(data_path("t200", "t200_14v.csv")), str(data_path("t200", "t200_16v.csv")),
                 "-o", str(tmp_path / "x.toml")) == 2               # two tables need two groups


@pytest.mark.e2e
def test_cli_duty_cycle_sweep(tmp_path, made):
    _, lc, _, _, _ = made
    out = tmp_path / "duty.csv"
    assert calib("sweep", *FAST, "--loadcell", str(lc), "--unit", "duty", "--min", "-25", "--max", "25", "--step", "25",
                 "--settle-s", "0.05", "--average-s", "0.1", "--ramp-us-per-s", "20000", "--quiet", "-o", str(out),
                 "--silence-s", "5") == 0
    rows = list(csv.DictReader(x for x in out.read_text().splitlines() if not x.startswith("#")))
    assert [float(r["pwm_us"]) for r in rows] == [1600.0, 1500.0, 1400.0, 1500.0]
    assert [float(r["duty_pct"]) for r in rows] == [25.0, 0.0, -25.0, 0.0]


def test_cli_rejects_unsafe_sweep_settings(tmp_path, capsys):
    # range-checked at the command line (liva_fsw/app/cli/ranges.py): a usage error, exit 2
    for opt in (["--ramp-us-per-s", "-100"], ["--average-s", "0"], ["--max-current-a", "nan"]):
        with pytest.raises(SystemExit) as ei:
            calib("sweep", *FAST, *opt, "--quiet", "-o", str(tmp_path / "s.csv"))
        assert ei.value.code == 2
        err = capsys.readouterr().err
        assert f"argument {opt[0]}" in err and ("outside the allowed range" in err or "is not a number" in err)
