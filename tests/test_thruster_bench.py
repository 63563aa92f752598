"""Bench instruments over a real pty, the simulated bench, and the sweep's safety paths (paper §2.5)."""

import numpy as np

from liva_fsw.core.constants import STANDARD_GRAVITY_M_S2
import pytest

from liva_fsw.calib import bench_instruments as bi
from liva_fsw.calib.sweep import SweepConfig, run_sweep, sweep_plan
from liva_fsw.core.constants import STANDARD_GRAVITY_M_S2
from liva_fsw.core.registry import load
from liva_fsw.sim.thruster_bench import SimBench, SimBenchThrusterOutput, load_bench_spec
from polling import wait_until  # noqa: E402

FAST = {"sample_rate_hz": 400, "time_constant_s": 0.01, "dead_time_s": 0.0, "slew_limit_n_per_s": 1e6,
        "garbage_rate": 0.0}


# ----------------------------------------------------------------------------------------------
# line format
# ----------------------------------------------------------------------------------------------

def test_line_format_round_trip_and_checksum():
    line = bi.format_line(12345, "R", -81234, 12.5, 15.9)
    assert line.startswith("$BENCH,12345,R,-81234,12.500,15.900*") and line.endswith("\r\n")
    assert bi.parse_line(line.encode()) == (12.345, "R", -81234.0, 12.5, 15.9)
    assert bi.parse_line("$BENCH,10,F,3.2500,1.000,16.000") == (0.01, "F", 3.25, 1.0, 16.0)   # no checksum: accepted
    body = line[1:line.index("*")]
    bad = "$" + body + "*" + ("00" if line[-4:-2] != "00" else "11")
    for garbage, why in [(bad, "checksum"), ("hello", "'\\$'"), ("$BENCH,1,R,5,1.0", "fields"),
                         ("$BENCH,1,X,5,1.0,16.0", "kind"), ("$BENCH,1,R,5.5,1.0,16.0", "parse"),
                         ("$BENCH,1,F,nan,1.0,16.0", "non-finite"), ("$BENCH,-1,F,1,1.0,16.0", "negative"),
                         ("$BENCH,1,F,1,1.0,-3", "out of range"), (b"\xff\xfe$BENCH", "ASCII")]:
        with pytest.raises(bi.LineError, match=why):
            bi.parse_line(garbage)


def test_feed_counts_and_lever_eq18():
    cal = bi.LoadCellCal(offset=1000.0, counts_per_n=100.0, l1_m=0.3, l2_m=0.15)
    r = bi.BenchInstruments(None, loadcell=cal, clock=lambda: 1.0)
    s = r.feed(bi.format_line(5, "R", 1000 + 100 * 20, 3.0, 16.0))
    assert s.force_cell_n == pytest.approx(20.0)
    assert s.thrust_n == pytest.approx(10.0)        # F_T = F_measured * l2 / l1 (eq. 18)
    assert r.feed("garbage\n") is None and r.feed("$BENCH,1,R\n") is None
    assert r.stats()["accepted"] == 1 and r.stats()["rejected"] == 2
    # raw counts without a scale: NaN, never a made-up force
    r2 = bi.BenchInstruments(None, clock=lambda: 1.0)
    assert np.isnan(r2.feed(bi.format_line(5, "R", 1234, 3.0, 16.0)).thrust_n)


# ----------------------------------------------------------------------------------------------
# the pty
# ----------------------------------------------------------------------------------------------

@pytest.fixture
def bench():
    b = SimBench(load_bench_spec(**FAST), seed=3).start()
    yield b
    b.stop()


@pytest.mark.e2e
def test_pty_reader_rejects_garbage_and_counts_it(bench):
    with bi.BenchInstruments(bench.port, loadcell=bi.LoadCellCal(counts_per_n=2245.7)) as r:
        r.wait_samples(20, timeout=5)
        before = r.rejected
        bench.inject(b"boot: HX711 ready\r\n")                       # a banner
        bench.inject(b"\x00\xff\x13garbage\x80\n")                    # binary junk
        bench.inject(b"$BENCH,1,R,12,0.0,16.0*00\r\n")               # wrong checksum
        got = r.wait_samples(40, timeout=5)
        assert wait_until(lambda: r.rejected - before == 3, 3)
        assert r.rejected - before == 3
        assert r.last_reject.startswith("bad checksum")
        assert all(np.isfinite(s.thrust_n) for s in got)
        # stamps are the host clock at reception, increasing
        ts = [s.t for s in got]
        assert ts == sorted(ts)


@pytest.mark.e2e
def test_pty_tare_and_scale_by_known_weight(bench):
    sp = bench.spec
    r = bi.BenchInstruments(bench.port, loadcell=bi.LoadCellCal(l1_m=sp.l1_m, l2_m=sp.l2_m)).open()
    try:
        cal = r.tare(200)
        assert abs(cal.offset - sp.offset_counts) < 5 * sp.noise_counts / np.sqrt(200) + 1
        t_hang = r.clock()
        bench.hang_mass(2.0)
        # readings printed before the mass was hung may still be on the line: wait for one with it
        step = abs(sp.counts_per_n) * 2.0 * STANDARD_GRAVITY_M_S2
        assert wait_until(lambda: any(abs(s.reading - cal.offset) > step / 2 for s in r.since(t_hang)))
        r.wait_samples(5, 5)
        cal = r.scale_by_known_weight(2.0, 200)
        assert cal.counts_per_n == pytest.approx(sp.counts_per_n, rel=2e-3)
        bench.hang_mass(0.0)
        r.wait_samples(5, 5)
        s = r.wait_samples(50, 5)
        assert abs(np.mean([x.force_cell_n for x in s])) < 0.05
        with pytest.raises(ValueError, match="known mass"):
            r.scale_by_known_weight(-1.0, 5)
        with pytest.raises(ValueError, match="changed the reading by only"):
            r.scale_by_known_weight(2.0, 100)           # nothing hung
    finally:
        r.close()


def test_loadcell_file_round_trip(tmp_path):
    cal = bi.LoadCellCal(offset=84200.5, counts_per_n=2245.25, l1_m=0.3, l2_m=0.15, sign=-1.0)
    p = tmp_path / "lc.toml"
    bi.save_loadcell(cal, p, "test")
    assert bi.load_loadcell(p) == cal
    p.write_text("[loadcell]\nsign = 2\n")
    with pytest.raises(Exception, match="loadcell.sign"):
        bi.load_loadcell(p)


# ----------------------------------------------------------------------------------------------
# the sweep and its safety
# ----------------------------------------------------------------------------------------------

def test_sweep_plan_both_directions():
    plan = sweep_plan(1100, 1900, 100, 1500)
    pw = [p for p, _ in plan]
    assert pw[0] == 1600 and pw[3] == 1900 and min(pw) == 1100 and pw[-1] == 1500
    ups = {p for p, d in plan if d > 0}
    downs = {p for p, d in plan if d < 0}
    assert {1200, 1300, 1400, 1600, 1700, 1800} <= ups & downs
    with pytest.raises(ValueError):
        sweep_plan(1550, 1900, 10, 1500)


def _open(**opts):
    o = SimBenchThrusterOutput({**FAST, **opts})
    o.open()
    sp = o.spec
    r = bi.BenchInstruments(o.serial_port, loadcell=bi.LoadCellCal(offset=sp.offset_counts, counts_per_n=sp.counts_per_n,
                                                                 l1_m=sp.l1_m, l2_m=sp.l2_m)).open()
    return o, r


def _cfg(plan, **kw):
    base = dict(settle_s=0.04, average_s=0.1, ramp_us_per_s=20000.0, max_current_a=40.0, neutral_settle_s=0.05,
                silence_s=0.5)
    base.update(kw)
    return SweepConfig(plan, **base)


@pytest.mark.e2e
def test_over_current_abort_leaves_neutral():
    o, r = _open()
    try:
        res = run_sweep(o, r, _cfg(sweep_plan(1100, 1900, 50, 1500), max_current_a=5.0))
        assert res.aborted and "over-current" in res.aborted
        # it stopped on the way up, before the currents above 5 A were ever averaged into a step
        assert all(s.current_a < 5.0 for s in res.steps) and max(s.pwm_us for s in res.steps) < 1800
        assert o.bench.pwm_us == 1500.0 and res.final_output_us[0] == 1500.0 and res.neutral_confirmed is True
        assert np.all(o.output() == 1500.0)
    finally:
        r.close()
        o.close()


@pytest.mark.e2e
@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_neutral_on_any_error_and_ctrl_c(exc):
    o, r = _open()
    try:
        def progress(k, n, st):
            if k == 0:
                raise exc
        with pytest.raises(type(exc)):
            run_sweep(o, r, _cfg(sweep_plan(1100, 1900, 50, 1500)), progress=progress)
        assert o.bench.pwm_us == 1500.0 and o.last_commanded[0] == 1500.0
    finally:
        r.close()
        o.close()


@pytest.mark.e2e
def test_silent_instruments_abort_to_neutral():
    o, r = _open()
    try:
        def progress(k, n, st):
            if k == 1:
                o.bench.silent = True
        res = run_sweep(o, r, _cfg(sweep_plan(1100, 1900, 50, 1500), silence_s=0.2), progress=progress)
        assert res.aborted and ("no reading" in res.aborted or "only 0 readings" in res.aborted)
        assert o.bench.pwm_us == 1500.0
    finally:
        r.close()
        o.close()


@pytest.mark.e2e
@pytest.mark.realtime
def test_ramp_rate_is_limited():
    o, r = _open()
    try:
        ramp = 2000.0
        res = run_sweep(o, r, _cfg([(1700.0, 1), (1300.0, -1)], ramp_us_per_s=ramp, settle_s=0.15, average_s=0.15))
        assert res.aborted is None and len(res.steps) == 2
        log = o.bench.pwm_log
        assert len(log) > 20
        # split the log into monotone ramps; over each, the PWM moved no faster than the limit
        # (over a whole ramp the scheduling jitter of single stamps does not matter)
        runs, cur = [], [log[0]]
        for a, b in zip(log, log[1:]):
            if len(cur) >= 2 and (b[1] - a[1]) * (cur[-1][1] - cur[-2][1]) < 0:
                runs.append(cur)
                cur = [a]
            cur.append(b)
        runs.append(cur)
        assert len(runs) >= 3                     # up to 1700, down to 1300, back to neutral
        for run in runs:
            (t0, p0), (t1, p1) = run[1], run[-1]  # from the first increment's stamp
            assert abs(p1 - p0) <= 1.1 * ramp * (t1 - t0) + 5.0, (p0, p1, t1 - t0)
        assert max(abs(b[1] - a[1]) for a, b in zip(log, log[1:])) < 400.0
        # while holding a step the command is refreshed (keep-alive for drivers that time out stale commands)
        assert o.n_sent >= len(log) + 8
    finally:
        r.close()
        o.close()


@pytest.mark.e2e
def test_driver_registered_and_sanitises():
    cls = load("thrusters", "sim-bench")
    assert cls is SimBenchThrusterOutput
    with cls({**FAST, "bench_channel": 2}) as o:
        sent = o.command([np.nan, 1500, 2500.0, 1500, 1500, 1500])
        assert sent[0] == 1500.0 and sent[2] == 1900.0
        assert o.bench.pwm_us == 1900.0
        assert o.stats()["rejected_non_finite"] == 1 and o.stats()["clamped"] == 1
        o.neutral()
        assert o.bench.pwm_us == 1500.0
    with pytest.raises(Exception, match="bench_channel"):
        cls({"bench_channel": 9})
    with pytest.raises(Exception, match="override"):
        cls({"no_such_field": 1})
