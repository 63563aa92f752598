"""Thruster dynamics as data: the calibration file's [[dynamics]] (validated by the core's
loader, documented defaults otherwise), the simulated bench thruster that has them, and the step
response of `liva-fsw calib thrusters step` that measures them back."""
import argparse
import math

import numpy as np
import pytest

from liva_fsw.app.cli import calib as calib_cli
from liva_fsw.calib.step_response import StepRecord, fit_steps, response, step_kind
from liva_fsw.core.config import ConfigError, data_path
from liva_fsw.core.thruster import ThrusterDynamics, default_dynamics, load_thruster_model
from liva_fsw.sim.thruster_bench import SimBench, load_bench_spec

NAMES = ("T1", "T2", "T3", "T4", "T5", "T6")
DYN = """
[[dynamics]]
thrusters = {names}
dead_time_s = {dead}
spin_up_time_constant_s = 0.1
spin_down_time_constant_s = 0.05
slew_limit_n_per_s = {slew}
measured = true
source = "test"
"""


def _tables_only() -> str:
    """The shipped calibration file without its [[dynamics]] (the step mode appends them last)."""
    text = data_path("thrusters.toml").read_text()
    i = text.find("# Thruster dynamics:")
    return text if i < 0 else text[:i]


def _cal(tmp_path, extra: str):
    p = tmp_path / "cal.toml"
    p.write_text(_tables_only() + extra)
    return p


# --- the data and the loader --------------------------------------------------------------------

def test_defaults_are_documented_and_used_where_a_file_has_none(tmp_path):
    d = default_dynamics()
    assert (d.dead_time_s, d.spin_up_time_constant_s, d.spin_down_time_constant_s, d.slew_limit_n_per_s) == \
        (0.11, 0.12, 0.06, 250.0)
    assert not d.measured and "110" in d.source
    text = data_path("thruster_dynamics.toml").read_text()
    assert "MEASURED" in text and "ASSUMED" in text and "t/11112" in text
    m = load_thruster_model(_cal(tmp_path, ""), NAMES)
    assert all(x == d for x in m.dynamics)


def test_a_dynamics_table_per_thruster(tmp_path):
    extra = DYN.format(names='["T1", "T2"]', dead=0.05, slew=300.0) + DYN.format(names='["T3"]', dead=0.02, slew="inf")
    m = load_thruster_model(_cal(tmp_path, extra), NAMES)
    assert m.dynamics[0].dead_time_s == 0.05 and m.dynamics[1].measured
    assert m.dynamics[2].dead_time_s == 0.02 and math.isinf(m.dynamics[2].slew_limit_n_per_s)
    assert m.dynamics[3] == default_dynamics()


@pytest.mark.parametrize("names,dead,slew,match", [
    ('["T1"]', -0.01, 300, "dead_time_s"),
    ('["T1"]', 2.0, 300, "dead_time_s"),
    ('["T1"]', "nan", 300, "dead_time_s"),
    ('["T1"]', 0.1, 0.0, "slew_limit_n_per_s"),
    ('["T1"]', 0.1, "-inf", "slew_limit_n_per_s"),
    ('["T9"]', 0.1, 300, "T9"),
    ('"T1"', 0.1, 300, "thrusters"),
])
def test_bad_dynamics_are_refused_naming_the_key(tmp_path, names, dead, slew, match):
    with pytest.raises(ConfigError, match=match):
        load_thruster_model(_cal(tmp_path, DYN.format(names=names, dead=dead, slew=slew)), NAMES)


def test_a_thruster_in_two_dynamics_tables_is_refused(tmp_path):
    extra = DYN.format(names='["T1"]', dead=0.1, slew=300) + DYN.format(names='["T1", "T2"]', dead=0.1, slew=300)
    with pytest.raises(ConfigError, match="one dynamics table"):
        load_thruster_model(_cal(tmp_path, extra), NAMES)


# --- the model against the simulated thruster ----------------------------------------------------

@pytest.mark.parametrize("p0,p1", [(1500, 1900), (1900, 1500), (1600, 1800), (1800, 1600), (1700, 1300)])
def test_closed_form_response_matches_the_simulated_thruster(p0, p1):
    """The fit's closed form against the bench's own integration (0.25 ms steps), including a
    slew-limited full step and a reversal through zero."""
    spec = load_bench_spec()
    b = SimBench(spec, neutral_us=p0)
    f0 = float(spec.thrust_at(p0))
    b._thrust = f0
    b._history.clear()
    b._history.append((-math.inf, float(p0)))
    b._history.append((0.0, float(p1)))
    t = np.arange(1, 1200) * 1e-3
    sim = []
    prev = 0.0
    for tk in t:
        b._advance(prev, tk)
        prev = tk
        sim.append(b._thrust)
    f1 = float(spec.thrust_at(p1))
    model = response(t, f0, f1, spec.dead_time_s, spec.spin_up_time_constant_s, spec.spin_down_time_constant_s,
                     spec.slew_limit_n_per_s, step_kind(f0, f1))
    assert np.max(np.abs(np.array(sim) - model)) < 0.01 * max(abs(f1 - f0), 1.0)


def _synthetic(steps, dyn, rate=400.0, noise=0.05, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    t_cmd = 10.0
    for f0, f1 in steps:
        t = t_cmd + np.arange(-0.3, 1.2, 1.0 / rate)
        y = response(t - t_cmd, f0, f1, *dyn, step_kind(f0, f1)) + rng.normal(0, noise, t.size)
        ts = np.floor((t - 5.0) * 1000) / 1000              # whole-ms microcontroller stamps
        lat = 2e-4 + rng.exponential(2e-3, t.size)           # the host reads late, by varying amounts
        out.append(StepRecord(0, 0, t_cmd, t + lat, ts, y, np.zeros_like(y)))
        t_cmd += 3.0
    return out


def test_fit_recovers_known_dynamics_from_late_jittery_reads():
    dyn = (0.08, 0.15, 0.05, 200.0)
    fit = fit_steps(_synthetic([(0, 20), (20, 0), (0, -20), (-20, 0), (0, 45), (45, 0)], dyn))
    assert fit.dead_time_s == pytest.approx(0.08, abs=1e-3)
    assert fit.spin_up_time_constant_s == pytest.approx(0.15, rel=0.02)
    assert fit.spin_down_time_constant_s == pytest.approx(0.05, rel=0.03)
    assert fit.slew_identified and fit.slew_limit_n_per_s == pytest.approx(200.0, rel=0.03)
    # the host's reception times instead: the read latency (2 ms mean) lands in the dead time
    fh = fit_steps(_synthetic([(0, 20), (20, 0), (0, 45), (45, 0)], dyn), time_base="host")
    assert fh.dead_time_s > fit.dead_time_s


def test_fit_says_when_it_cannot_see_a_slew_limit_or_a_step():
    fit = fit_steps(_synthetic([(0, 10), (10, 0)], (0.05, 0.1, 0.05, 1e4)))
    assert math.isinf(fit.slew_limit_n_per_s) and not fit.slew_identified
    assert any("slew limit not binding" in n for n in fit.notes)
    up_only = fit_steps(_synthetic([(0, 10), (0, 12)], (0.05, 0.1, 0.05, 1e4)))
    assert math.isnan(up_only.spin_down_time_constant_s) and any("no spin-down" in n for n in up_only.notes)
    with pytest.raises(ValueError, match="no step changed the thrust"):
        fit_steps(_synthetic([(0, 0.01), (0.01, 0)], (0.05, 0.1, 0.05, 1e4)))
    with pytest.raises(ValueError, match="no steps"):
        fit_steps([])


# --- end to end on the simulated bench ---------------------------------------------------------

def calib(*argv) -> int:
    p = argparse.ArgumentParser()
    calib_cli.register(p.add_subparsers())
    a = p.parse_args(["calib", "thrusters", *argv])
    return a.func(a)


@pytest.mark.realtime
@pytest.mark.e2e
def test_step_mode_recovers_the_bench_and_writes_the_calibration(tmp_path):
    """`calib thrusters step` on the simulated bench (400 Hz load cell) recovers its dead time and
    time constants within the sampling resolution (2.5 ms) and writes them into a copy of the
    shipped calibration file (its tables only), tables untouched; `fit -o` onto that file keeps them."""
    rate = 400.0
    opts = ["--driver-opt", f"sample_rate_hz={rate:g}"]
    lc, cal = tmp_path / "lc.toml", tmp_path / "cal.toml"
    cal.write_text(_tables_only())
    assert calib("loadcell", *opts, "--known-mass-kg", "2", "--samples", "100", "--l1-m", "0.3", "--l2-m", "0.15",
                 "-o", str(lc)) == 0
    assert calib("step", *opts, "--loadcell", str(lc), "--pre-s", "0.7", "--hold-s", "1.2", "--silence-s", "5",
                 "--raw", str(tmp_path / "raw.csv"), "--calibration", str(cal), "--quiet") == 0
    truth = load_bench_spec().dynamics
    before = load_thruster_model(data_path("thrusters.toml"), NAMES)
    m = load_thruster_model(cal, NAMES)
    res = 1.0 / rate
    for d in m.dynamics:
        assert d.measured and "calib thrusters step" in d.source
        assert abs(d.dead_time_s - truth.dead_time_s) <= res
        assert abs(d.spin_up_time_constant_s - truth.spin_up_time_constant_s) <= res
        assert abs(d.spin_down_time_constant_s - truth.spin_down_time_constant_s) <= res
        assert d.slew_limit_n_per_s == pytest.approx(truth.slew_limit_n_per_s, rel=0.05)
    for a, b in zip(before.tables, m.tables):
        np.testing.assert_array_equal(a.pwm_us, b.pwm_us)
        np.testing.assert_array_equal(a.thrust_n, b.thrust_n)
    # the refit of the raw file gives the same numbers
    cal2 = tmp_path / "cal2.toml"
    cal2.write_text(_tables_only())
    assert calib("step", "--refit", str(tmp_path / "raw.csv"), "--calibration", str(cal2), "--thrusters", "T1") == 0
    m2 = load_thruster_model(cal2, NAMES)
    assert m2.dynamics[0].dead_time_s == pytest.approx(m.dynamics[0].dead_time_s, abs=1e-5)
    assert m2.dynamics[1] == default_dynamics()               # only T1 was given
    # a new PWM table fitted onto the file keeps the measured dynamics
    assert calib("fit", str(data_path("sim_bench_sweep.csv")), "-o", str(cal)) == 0
    assert load_thruster_model(cal, NAMES).dynamics == m.dynamics


@pytest.mark.realtime
@pytest.mark.e2e
def test_step_mode_over_current_aborts_at_neutral(tmp_path, capsys):
    lc = tmp_path / "lc.toml"
    opts = ["--driver-opt", "sample_rate_hz=400"]
    assert calib("loadcell", *opts, "--known-mass-kg", "2", "--samples", "60", "-o", str(lc)) == 0
    code = calib("step", *opts, "--loadcell", str(lc), "--steps", "1500:1900", "--pre-s", "0.3", "--hold-s", "1.0",
                 "--max-current-a", "5", "--raw", str(tmp_path / "raw.csv"), "--calibration", str(tmp_path / "none.toml"))
    err = capsys.readouterr().err
    assert code == 3 and "over-current" in err and "neutral, confirmed by the board" in err
    assert not (tmp_path / "none.toml").exists()


@pytest.mark.realtime
def test_step_aborts_when_the_board_does_not_output_the_step():
    """A driver that lost its link holds neutral: the board then reports neutral while the step
    asks for 1700 us.  The step test stops (no fit of a step that never happened), at neutral."""
    from liva_fsw.calib.bench_instruments import BenchInstruments, LoadCellCal
    from liva_fsw.calib.step_response import StepConfig, run_steps
    from liva_fsw.sim.thruster_bench import SimBenchThrusterOutput

    class Stuck(SimBenchThrusterOutput):
        def output(self):                       # the board says: neutral, whatever was commanded
            return self.pwm_neutral.copy()

    out = Stuck({"sample_rate_hz": 400, "garbage_rate": 0.0})
    out.open()
    sp = out.spec
    inst = BenchInstruments(out.serial_port, loadcell=LoadCellCal(offset=sp.offset_counts, counts_per_n=sp.counts_per_n,
                                                                   l1_m=sp.l1_m, l2_m=sp.l2_m)).open()
    try:
        res = run_steps(out, inst, StepConfig([(1500.0, 1700.0)], pre_s=0.2, baseline_s=0.1, hold_s=0.3, tare_samples=0))
    finally:
        inst.close()
        out.close()
    assert res.aborted and "board reports 1500" in res.aborted and not res.steps
    assert res.final_output_us[0] == 1500.0
