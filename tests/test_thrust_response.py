"""The thrust model behind F_hat (liva_fsw.core.thrust_response): what the thrusters make now,
from the commands sent, for an i-PID flown on thrusters with dynamics."""
import math

import numpy as np
import pytest

from liva_fsw.core.config import ConfigError
from liva_fsw.core.thrust_response import (TR_F, configure_thrust_response, new_thrust_response, tr_advance,
                                          tr_push)
from liva_fsw.core.thruster import ThrusterDynamics
from liva_fsw.core.vehicle import load_vehicle
from liva_fsw.sim.plant import plant_arrays, thrusters_step
from liva_fsw.sim.runner import simulate
from liva_fsw.sim.scenarios import load_scenario

DYN = ThrusterDynamics(0.11, 0.12, 0.06, float("inf"))


def _model(dyn=DYN, n=1, latency=0.0):
    tr_x, tr_t, tr_f, tr_meta = new_thrust_response(n)
    configure_thrust_response(tr_x, tr_meta, [dyn] * n, latency)
    return tr_x, tr_t, tr_f, tr_meta


def _at(tr, t):
    tr_x, tr_t, tr_f, tr_meta = tr
    tr_advance(tr_x, tr_t, tr_f, tr_meta, t)
    return tr_x[:, TR_F].copy()


def test_step_waits_the_dead_time_then_rises_first_order():
    tr = _model(latency=0.004)
    _at(tr, 0.0)
    tr_push(tr[1], tr[2], tr[3], 0.0, np.array([10.0]))
    assert _at(tr, 0.05)[0] == 0.0
    assert _at(tr, 0.1139)[0] == 0.0                           # dead time 0.11 + latency 0.004
    assert _at(tr, 0.114 + 0.12)[0] == pytest.approx(10.0 * (1 - math.exp(-1)), rel=1e-12)
    # falling back to zero uses the spin-down time constant from where it is
    f0 = _at(tr, 1.0)[0]
    tr_push(tr[1], tr[2], tr[3], 1.0, np.array([0.0]))
    # inside the new command's dead time it still rises toward the old one
    assert _at(tr, 1.114)[0] == pytest.approx(10.0 + (f0 - 10.0) * math.exp(-0.114 / 0.12), rel=1e-12)
    f1 = _at(tr, 1.114)[0]
    assert _at(tr, 1.174)[0] == pytest.approx(f1 * math.exp(-1), rel=1e-12)


def test_the_slew_limit_binds_on_a_large_step():
    tr = _model(ThrusterDynamics(0.0, 0.12, 0.06, 250.0))
    _at(tr, 0.0)
    tr_push(tr[1], tr[2], tr[3], 0.0, np.array([40.0]))
    assert _at(tr, 0.01)[0] == pytest.approx(2.5, rel=1e-12)   # 250 N/s x 10 ms, not 40 (1 - e^-1/12)


def test_a_second_command_at_the_same_time_replaces_the_first_and_an_older_one_is_ignored():
    tr = _model()
    _at(tr, 0.0)
    tr_push(tr[1], tr[2], tr[3], 0.0, np.array([10.0]))
    tr_push(tr[1], tr[2], tr[3], 0.0, np.array([-5.0]))        # e.g. a command, then neutral
    assert tr[3][1] == 1
    tr_push(tr[1], tr[2], tr[3], -0.5, np.array([99.0]))       # older than the newest: ignored
    assert tr[3][1] == 1
    assert _at(tr, 0.11 + 10.0)[0] == pytest.approx(-5.0, abs=1e-9)


def test_the_model_is_the_plants_thruster():
    """Same calibration table, same dynamics, a PWM sent every step: the model's thrust at
    t_{k+1} is the plant's thrust over step k (the plant's first order per step is the exact
    one but for a reversal inside a step, which the model splits at zero)."""
    v = load_vehicle()
    dyn = [ThrusterDynamics(0.11, 0.12, 0.06, 250.0), ThrusterDynamics(0.05, 0.2, 0.1, float("inf"))] * 3
    dt = 1e-3
    plant = plant_arrays(v, truth_thrusters=False, dynamics=dyn, dt=dt)
    tr = _model(n=6)
    configure_thrust_response(tr[0], tr[3], dyn, 0.0)
    rng = np.random.default_rng(3)
    pwm = np.full(6, 1500.0)
    _at(tr, 0.0)
    worst = 0.0
    for k in range(3000):
        if k % 37 == 0:
            pwm = rng.uniform(1150.0, 1850.0, 6)
        thrusters_step(plant, pwm)
        tr_push(tr[1], tr[2], tr[3], k * dt, v.thrusters.pwm_to_force(pwm))
        worst = max(worst, float(np.max(np.abs(_at(tr, (k + 1) * dt) - plant.thrust_n))))
    # equal but for the plant's 1 ms steps through a reversal (the plant keeps spin-down for the
    # whole step that crosses zero, the model switches to spin-up at zero): 0.3 N of a 90 N range
    assert worst < 0.3
    assert worst > 0.0


def test_ring_overrun_keeps_the_newest_commands():
    tr = _model(ThrusterDynamics(0.0, 0.0, 0.0, float("inf")), n=1)
    tr_x, tr_t, tr_f, tr_meta = new_thrust_response(1, ring=8)
    configure_thrust_response(tr_x, tr_meta, [ThrusterDynamics(0.0, 0.0, 0.0, float("inf"))], 0.0)
    tr = (tr_x, tr_t, tr_f, tr_meta)
    _at(tr, 0.0)
    for k in range(20):                                        # 20 commands, never advanced
        tr_push(tr_t, tr_f, tr_meta, k * 0.01, np.array([float(k)]))
    assert _at(tr, 1.0)[0] == 19.0


def test_bad_model_settings_are_refused():
    tr_x, _, _, tr_meta = new_thrust_response(2)
    with pytest.raises(ValueError, match="one ThrusterDynamics per thruster"):
        configure_thrust_response(tr_x, tr_meta, [DYN], 0.0)
    with pytest.raises(ValueError, match="latency"):
        configure_thrust_response(tr_x, tr_meta, [DYN, DYN], float("nan"))


def test_the_paper_scenarios_fly_without_it_and_the_vehicle_ones_with_it():
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.core.pipeline import ControlPipeline
    v = load_vehicle()
    p = ControlPipeline(v, load_gains("hybrid"), "hybrid", 1e-3)
    assert not p.thrust_model_on
    p.set_thrust_model(v.thrusters.dynamics, 0.004)
    assert p.thrust_model_on
    p.set_thrust_model(None)
    assert not p.thrust_model_on
    assert load_scenario("vehicle-tracking").thrust_model and load_scenario("vehicle-tracking").thruster_dynamics
    assert not load_scenario("tracking").thruster_dynamics


@pytest.mark.slow
def test_an_f_hat_that_knows_the_thrusters_lag_tracks_through_the_vehicle_path():
    """vehicle-tracking, hybrid, 30 s: with the model behind F_hat the i-PID tracks; with F_hat
    taking the command for the thrust (the paper's assumption) it fights its own thrusters."""
    sc = load_scenario("vehicle-tracking")
    on = simulate(sc, "hybrid", seed=3, duration_s=30.0)
    off = simulate(sc.with_(thrust_model=False), "hybrid", seed=3, duration_s=30.0)
    assert on.status == off.status == "ok"
    for ax in ("x", "y", "z", "psi"):
        assert on.metrics["iae"][ax] < off.metrics["iae"][ax] / 3, ax
    assert on.metrics["isci"] < off.metrics["isci"] / 3


def test_the_daemon_carries_the_model_when_its_backend_thrusters_lag(tmp_path):
    from liva_fsw.app.daemon.config import load_daemon_config
    from liva_fsw.core.config import data_path
    from liva_fsw.sim.backend import SimBackend
    base = (data_path("daemon_sim.toml")).read_text()
    for scenario, lag in (("tracking", False), ("vehicle-tracking", True)):
        f = tmp_path / f"{scenario}.toml"
        f.write_text(base.replace('scenario = "tracking"', f'scenario = "{scenario}"'))
        cfg = load_daemon_config(f)
        assert cfg.sim.scenario == scenario
        assert SimBackend(cfg).thrusters_have_dynamics() is lag
        assert cfg.thrust_model == "auto" and cfg.thrust_model_latency_s == 0.004
    f = tmp_path / "typo.toml"
    f.write_text(base.replace('thrust_model = "auto"', 'thrust_model = "calibraton"'))
    with pytest.raises(ConfigError, match="thrust_model"):
        load_daemon_config(f)


def test_the_dead_time_predictor_closes_the_feedback_on_the_state_h_ahead():
    """An i-PID axis with predict_s = H: y_ddot = F_hat + a u_applied(s) integrated H ahead from
    (y, y_dot), the PID terms on e_p = y*(t + H) - y_p.  Checked against the closed form for a
    constant forecast u_applied = u0."""
    from liva_fsw.core.controllers import CS_ROWS, G_ROWS, MODE_IPID, ROW, ROW_MODE, control_law
    G = np.zeros((G_ROWS, 6))
    G[ROW_MODE] = MODE_IPID
    G[ROW["K_P"]], G[ROW["K_D"]], G[ROW["a"]] = 2.0, 0.5, 1.5
    G[ROW["predict_s"]] = 0.12
    y, yd = np.full(6, 0.1), np.full(6, 0.2)
    ydd, wdd = np.full(6, 0.3), np.full(6, 0.1)           # F_hat = 0.3 - 1.5 * 0.1 = 0.15
    ref = np.zeros((3, 6))
    ref[0], ref[1], ref[2] = 1.0, 0.4, 0.05
    u0, N = 0.25, 12
    u_fc = np.full((N, 6), u0)
    u, fh, e = np.zeros(6), np.zeros(6), np.zeros(6)
    control_law(1e-3, y, yd, ydd, wdd, ref, G, np.zeros((CS_ROWS, 6)), np.zeros(6), 1.0, u, fh, e,
                u_fc, 0.12 / N)
    H, acc = 0.12, 0.15 + 1.5 * u0
    yp, ydp = 0.1 + 0.2 * H + 0.5 * acc * H * H, 0.2 + acc * H
    ep, edp = 1.0 + 0.4 * H + 0.5 * 0.05 * H * H - yp, 0.4 + 0.05 * H - ydp
    assert e[0] == pytest.approx(ep, rel=1e-12)
    assert u[0] == pytest.approx(2.0 * ep + 0.5 * edp + (-0.15 + 0.05) / 1.5 + 2.0 * 0.0, rel=1e-9)
    # without a forecast (thrust model off) predict_s changes nothing
    u2, e2 = np.zeros(6), np.zeros(6)
    control_law(1e-3, y, yd, ydd, wdd, ref, G, np.zeros((CS_ROWS, 6)), np.zeros(6), 1.0, u2, fh, e2,
                u_fc, 0.0)
    assert e2[0] == pytest.approx(0.9) and u2[0] == pytest.approx(2.0 * 0.9 + 0.5 * 0.2 + (-0.15 + 0.05) / 1.5)


def test_forecast_sees_the_commands_already_sent_and_nothing_else():
    tr = _model(latency=0.0)
    _at(tr, 0.0)
    tr_push(tr[1], tr[2], tr[3], 0.0, np.array([10.0]))
    tr_push(tr[1], tr[2], tr[3], 0.05, np.array([-4.0]))
    out = np.zeros((8, 1))
    from liva_fsw.core.thrust_response import tr_forecast
    tr_forecast(tr[0], tr[1], tr[2], tr[3], 0.06, 0.04, out)     # t = 0.08 .. 0.36
    before = tr[0].copy()
    for j in range(8):
        tj = 0.06 + (j + 0.5) * 0.04
        ref = _model()
        _at(ref, 0.0)
        tr_push(ref[1], ref[2], ref[3], 0.0, np.array([10.0]))
        tr_push(ref[1], ref[2], ref[3], 0.05, np.array([-4.0]))
        assert out[j, 0] == pytest.approx(_at(ref, tj)[0], rel=1e-9, abs=1e-12), j
        fine = _model()                                           # 0.1 ms steps converge to it
        _at(fine, 0.0)
        tr_push(fine[1], fine[2], fine[3], 0.0, np.array([10.0]))
        tr_push(fine[1], fine[2], fine[3], 0.05, np.array([-4.0]))
        for tt in np.linspace(0.0, tj, int(round(tj / 1e-4)) + 1):
            _at(fine, tt)
        assert out[j, 0] == pytest.approx(fine[0][0, TR_F], abs=1e-6), j
    _at(tr, 0.06)
    assert np.array_equal(before[:, :6], tr[0][:, :6])          # the forecast changed nothing


def test_predict_s_is_a_gain_and_a_tuning_variable(tmp_path):
    from liva_fsw.app.tune import apply_x, layout_for, space
    from liva_fsw.core.controllers import load_gains
    g = load_gains("hybrid")
    assert all(g.get(ax, "predict_s") == 0.0 for ax in ("x", "psi"))
    with pytest.raises(ValueError, match="predict_s"):
        g.set("x", predict_s=2.0)
    lay = layout_for("hybrid", predict=True)
    assert lay[-2:] == [("predict", "position"), ("predict", "attitude")]
    assert ("predict", "position") not in layout_for("pid", predict=True)
    x0, lo, hi, _ = space(g, lay, 0.7, 0.3)
    assert x0[-1] == pytest.approx(0.11) and lo[-1] == 0.0 and hi[-1] == 0.3
    x = x0.copy()
    x[-2], x[-1] = 0.05, 0.2
    g2 = apply_x(g, x, lay)
    assert [g2.get(a, "predict_s") for a in ("x", "y", "z", "phi", "theta", "psi")] == [0.05] * 3 + [0.2] * 3
    f = tmp_path / "g.toml"
    f.write_text(g2.to_toml())
    assert load_gains("hybrid", f).get("psi", "predict_s") == pytest.approx(0.2)

