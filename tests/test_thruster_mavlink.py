"""The sweep drives the real MAVLink thruster driver unchanged: bench thruster on output 1 of the
simulated ArduSub board (MAVLink 2 over UDP on 127.0.0.1), instruments on the simulated bench's pty."""
import os

os.environ.setdefault("MAVLINK20", "1")
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from liva_fsw.calib.bench_instruments import BenchInstruments, LoadCellCal  # noqa: E402
from liva_fsw.calib.sweep import SweepConfig, run_sweep  # noqa: E402
from liva_fsw.core.registry import load  # noqa: E402
from liva_fsw.sim.ardusub import ArduSubBoard  # noqa: E402
from liva_fsw.sim.thruster_bench import SimBench, load_bench_spec  # noqa: E402

pytestmark = pytest.mark.e2e


@pytest.fixture
def rig(tmp_path):
    spec = load_bench_spec(sample_rate_hz=400, time_constant_s=0.01, dead_time_s=0.0, slew_limit_n_per_s=1e6,
                           garbage_rate=0.0)
    bench = SimBench(spec, seed=5).start()

    def on_output(t, pwm):
        # output 1 feeds the bench ESC; no pulse (0) means the ESC stops: neutral
        bench.set_pwm(float(pwm[0]) if pwm[0] > 0 else 1500.0)

    board = ArduSubBoard.udp(on_output=on_output).start()
    drv = load("thrusters", "mavlink")({"url": board.url, "params_file": str(tmp_path / "orig.json"),
                                        "neutral_confirm_timeout_s": 2.0})
    inst = BenchInstruments(bench.port, loadcell=LoadCellCal(offset=spec.offset_counts, counts_per_n=spec.counts_per_n,
                                                              l1_m=spec.l1_m, l2_m=spec.l2_m))
    yield spec, bench, board, drv, inst
    inst.close()
    drv.close()
    board.close()
    bench.stop()


def test_sweep_through_mavlink_board(rig):
    spec, bench, board, drv, inst = rig
    drv.open()
    inst.open()
    plan = [(1700.0, 1), (1900.0, 1), (1700.0, -1), (1500.0, -1), (1300.0, -1), (1100.0, -1), (1300.0, 1), (1500.0, 1)]
    # settle covers the board's ~50 Hz passthrough latency and the thruster's response
    res = run_sweep(drv, inst, SweepConfig(plan, settle_s=0.15, average_s=0.1, ramp_us_per_s=10000.0,
                                           max_current_a=40.0, neutral_settle_s=0.2, silence_s=0.5))
    assert res.aborted is None and len(res.steps) == len(plan)
    for st in res.steps:
        true = float(spec.thrust_at(st.pwm_us))
        assert abs(st.thrust_n - true) < 0.02 * 45.7 + 3 * st.thrust_std_n, (st.pwm_us, st.thrust_n, true)
    # neutral at the end, as the board itself reports it
    assert res.neutral_confirmed is True and res.final_output_us[0] == 1500.0
    assert bench.pwm_us == 1500.0


def test_over_current_through_mavlink_board_ends_neutral(rig):
    spec, bench, board, drv, inst = rig
    drv.open()
    inst.open()
    res = run_sweep(drv, inst, SweepConfig([(1900.0, 1)], settle_s=0.3, average_s=0.1, ramp_us_per_s=4000.0,
                                           max_current_a=10.0, neutral_settle_s=0.2, silence_s=0.5))
    assert res.aborted and "over-current" in res.aborted
    assert res.neutral_confirmed is True and res.final_output_us[0] == 1500.0
    assert np.isclose(bench.pwm_us, 1500.0)


@pytest.mark.realtime
def test_step_response_through_mavlink_board(tmp_path):
    """The step mode through the real MAVLink driver and the simulated board: the fitted dead time
    is the thruster's plus the board path's (command on the wire -> the board's output), the time
    constants are the thruster's."""
    from liva_fsw.calib.step_response import StepConfig, fit_steps, run_steps
    spec = load_bench_spec(sample_rate_hz=400, garbage_rate=0.0)
    bench = SimBench(spec, seed=5).start()
    board = ArduSubBoard.udp(on_output=lambda t, pwm: bench.set_pwm(float(pwm[0]) if pwm[0] > 0 else 1500.0)).start()
    drv = load("thrusters", "mavlink")({"url": board.url, "params_file": str(tmp_path / "orig.json"),
                                        "neutral_confirm_timeout_s": 2.0})
    inst = BenchInstruments(bench.port, loadcell=LoadCellCal(offset=spec.offset_counts, counts_per_n=spec.counts_per_n,
                                                              l1_m=spec.l1_m, l2_m=spec.l2_m))
    try:
        drv.open()
        inst.open()
        plan = [(1500.0, 1700.0), (1700.0, 1500.0), (1500.0, 1300.0), (1300.0, 1500.0)]
        res = run_steps(drv, inst, StepConfig(plan, pre_s=0.6, hold_s=1.0, tare_samples=0, max_current_a=40.0))
        assert res.aborted is None and res.neutral_confirmed is True and len(res.steps) == 4
        fit = fit_steps(res.steps)
        d = spec.dynamics
        assert d.dead_time_s <= fit.dead_time_s <= d.dead_time_s + 0.04, fit.dead_time_s
        assert fit.spin_up_time_constant_s == pytest.approx(d.spin_up_time_constant_s, rel=0.1)
        assert fit.spin_down_time_constant_s == pytest.approx(d.spin_down_time_constant_s, rel=0.15)
    finally:
        inst.close()
        drv.close()
        board.close()
        bench.stop()
