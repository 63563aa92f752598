"""The plant's thruster dynamics and the realistic path of the fast simulator (issue 10, part 2):
dead time + first-order spin-up/spin-down + slew limit per thruster, the board's rate and
per-command latency, the sensors' rates, latencies and stamps."""
import numpy as np
import pytest

from liva_fsw.core.config import ConfigError, data_path
from liva_fsw.core.controllers import load_gains
from liva_fsw.core.pipeline import ControlPipeline
from liva_fsw.core.thruster import ThrusterDynamics
from liva_fsw.core.trajectory import reference
from liva_fsw.core.vehicle import load_vehicle
from liva_fsw.sim.plant import Plant, truth_thruster_grids
from liva_fsw.sim.runner import simulate
from liva_fsw.sim.scenarios import load_scenario, realise, scenario_gains, slot_latencies

DT = 1e-3


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


def _step_response(vehicle, dyn, pwm0, pwm1, t_settle=1.0, t_after=1.0):
    """Thrust of T1 every step: settle at pwm0, then pwm1 from t = 0 (returned times from then)."""
    p = Plant(vehicle, dynamics=(dyn,) * 6, dt=DT)
    pw = np.full(6, 1500.0)
    pw[0] = pwm0
    for _ in range(int(t_settle / DT)):
        p.step(DT, pw)
    f0 = float(p.thrust_n[0])
    pw[0] = pwm1
    out = []
    for _ in range(int(t_after / DT)):
        p.step(DT, pw)
        out.append(float(p.thrust_n[0]))
    return f0, np.array(out)


def _t63(f0, f, f_end):
    k = int(np.argmax(np.abs(f - f0) >= 0.632 * abs(f_end - f0)))
    return (k + 1) * DT


def test_a_pwm_step_reaches_63_percent_after_dead_time_plus_tau(vehicle):
    d = vehicle.thrusters.dynamics[0]          # the calibration file's [[dynamics]]
    assert d.measured and d.dead_time_s == pytest.approx(0.1102)
    f_end = float(truth_thruster_grids(vehicle).thrust_n[0].max())     # for reference only
    f0, f = _step_response(vehicle, d, 1500.0, 1650.0)
    f_ss = f[-1]
    assert f0 == 0.0 and 0 < f_ss < f_end
    # nothing happens for the dead time (whole steps)
    n_dead = int(round(d.dead_time_s / DT))
    assert np.all(f[:n_dead - 1] == 0.0) and f[n_dead] != 0.0
    # small step (below the slew limit): 63 % at dead time + spin-up time constant
    assert f_ss / d.spin_up_time_constant_s < d.slew_limit_n_per_s
    assert _t63(f0, f, f_ss) == pytest.approx(d.dead_time_s + d.spin_up_time_constant_s, abs=1.5 * DT)
    # and back down: 63 % of the fall after dead time + spin-down time constant
    p0, g = _step_response(vehicle, d, 1650.0, 1500.0)
    assert _t63(p0, g, 0.0) == pytest.approx(d.dead_time_s + d.spin_down_time_constant_s, abs=1.5 * DT)
    assert abs(g[-1]) < 1e-3


def test_a_large_step_is_slew_limited(vehicle):
    d = ThrusterDynamics(0.02, 0.12, 0.06, 100.0)
    f0, f = _step_response(vehicle, d, 1500.0, 1900.0, t_after=2.0)
    rate = np.abs(np.diff(np.concatenate([[f0], f]))) / DT
    assert rate.max() == pytest.approx(100.0, rel=1e-9)               # never faster than the limit
    free = ThrusterDynamics(0.02, 0.12, 0.06, float("inf"))
    _, g = _step_response(vehicle, free, 1500.0, 1900.0, t_after=2.0)
    assert _t63(f0, f, f[-1]) > _t63(f0, g, g[-1]) + 0.05               # the limit costs time
    assert f[-1] == pytest.approx(g[-1], rel=1e-6)                       # same steady thrust


def test_through_zero_uses_the_spin_down_constant(vehicle):
    d = ThrusterDynamics(0.0, 0.5, 0.01, float("inf"))
    f0, f = _step_response(vehicle, d, 1700.0, 1300.0)
    # from +F toward -F: it falls with the fast constant until it crosses zero
    k0 = int(np.argmax(f <= 0.0))
    assert k0 * DT < 0.1
    # then grows (in reverse) with the slow one
    assert _t63(0.0, f[k0:], f[-1]) > 0.2


def test_without_dynamics_the_thrust_follows_at_once(vehicle):
    p = Plant(vehicle)
    pw = np.full(6, 1500.0)
    pw[0] = 1700.0
    p.step(DT, pw)
    g = truth_thruster_grids(vehicle)
    assert p.thrust_n[0] == pytest.approx(np.interp(1700.0, g.pwm_us[0], g.thrust_n[0]), abs=1e-9)
    assert p.thrust_n[0] > 0


def test_a_plant_with_dynamics_refuses_another_step(vehicle):
    p = Plant(vehicle, dynamics=True, dt=DT)
    with pytest.raises(ValueError, match="discretised for dt"):
        p.step(2e-3, np.full(6, 1500.0))


def test_the_daemons_world_follows_the_scenario(vehicle):
    from liva_fsw.sim.world import SimWorld
    w = SimWorld(vehicle, scenario="vehicle-tracking", mission_duration_s=1.0)
    assert w.plant.arrays.dyn_on[0] == 1
    assert SimWorld(vehicle, scenario="tracking", mission_duration_s=1.0).plant.arrays.dyn_on[0] == 0
    pw = np.full(6, 1500.0)
    pw[4] = 1700.0
    w._esc = type("E", (), {"_apply": staticmethod(lambda t: pw)})()
    w.advance_to(0.1)
    assert w.plant.thrust_n[4] == 0.0                 # still inside the 110 ms dead time
    w.advance_to(0.3)
    assert w.plant.thrust_n[4] > 0.0


# -- the realistic path in the fast simulator ------------------------------------------------
def test_the_paper_scenarios_keep_the_ideal_path():
    for name in ("tracking", "worst-case"):
        sc = load_scenario(name)
        assert not sc.thruster_dynamics and sc.esc_rate_hz == sc.rate_hz and sc.actuation_latency_s == 0
        assert sc.imu_rate_hz == sc.rate_hz and sc.camera_rate_hz == sc.rate_hz
        assert sc.imu_latency_s == 0 and sc.camera_latency_s == 0
        assert scenario_gains(sc) == name
    v = load_scenario("vehicle-tracking")
    assert v.thruster_dynamics and v.esc_rate_hz == 50 and v.imu_rate_hz == 200 and v.camera_rate_hz == 30
    assert v.camera_latency_s == 0.05 and v.camera_stamp == "capture" and v.imu_stamp == "reception"
    assert scenario_gains(v) == "vehicle"
    assert scenario_gains(load_scenario("vehicle-worst-case")) == "vehicle-worst-case"


def test_board_latencies_have_the_measured_median_and_p99():
    sc = load_scenario("vehicle-tracking")
    lat = slot_latencies(sc, 2_000_000, seed=3)
    assert np.median(lat) == pytest.approx(0.004, rel=0.02)
    assert np.quantile(lat, 0.99) == pytest.approx(0.0116, rel=0.03)
    assert np.array_equal(lat, slot_latencies(sc, 2_000_000, seed=3))
    fixed = slot_latencies(load_scenario("tracking-mavlink"), 1000, seed=3)
    assert np.all(fixed == 0.010)


def _path_scenario(tmp_path, body: str, base: str = "tracking"):
    text = data_path("scenarios", f"{base}.toml").read_text().replace(f'name = "{base}"', 'name = "path-test"')
    f = tmp_path / "path-test.toml"
    f.write_text(text + "\n" + body)
    return load_scenario(f)


def test_the_board_outputs_each_command_after_its_latency(tmp_path, vehicle):
    """Dynamics off: the thrust the plant made at step k is the true table of the command the
    board outputs then, i.e. the slot's PWM from slot step + its drawn latency on."""
    sc = _path_scenario(tmp_path, "[actuation]\nesc_rate_hz = 50.0\nlatency_s = 0.004\nlatency_p99_s = 0.0116\n")
    r = simulate(sc, "hybrid", duration_s=0.6)
    assert r.status == "ok"
    rl = realise(sc, vehicle.params, vehicle.thruster_names, reference(sc.reference).eval(0.0)[0], duration_s=0.6)
    lat = np.round(rl.slot_latency_s * 1000).astype(int)
    assert len(set(lat[:30])) > 2                                  # latencies do vary
    grid = truth_thruster_grids(vehicle)
    out_pwm = np.full(6, 1500.0)
    pending = []
    for k in range(r.n):
        if k % 20 == 0:
            pending.append((max([k + lat[k // 20]] + [a for a, _ in pending]), r.log["pwm"][k].copy()))
        while pending and pending[0][0] <= k:
            out_pwm = pending.pop(0)[1]
        expect = np.array([np.interp(out_pwm[i], grid.pwm_us[i], grid.thrust_n[i]) for i in range(6)])
        assert np.allclose(r.log["thrust"][k], expect, rtol=0, atol=1e-9), k


def test_the_estimator_gets_stamped_samples_at_sensor_rates_as_in_the_daemon(vehicle):
    """Replay vehicle-tracking's measurements the daemon's way: an IMU sample every 5 ms, 2 ms
    late, stamped at reception; a camera fix every 33 ms, 50 ms late, stamped at capture; ticks
    with hold and record_applied at each 50 Hz slot.  The PWM agrees digit for digit."""
    sc = load_scenario("vehicle-tracking")
    r = simulate(sc, "hybrid", duration_s=0.6)
    assert r.status == "ok"
    pipe = ControlPipeline(vehicle, load_gains("hybrid", scenario="vehicle"), "hybrid", r.dt)
    pipe.set_thrust_model(vehicle.thrusters.dynamics, sc.actuation_latency_s)   # as the daemon's
    ref = reference(sc.reference)
    meas = r.log["eta_meas"]
    n_cam = n_imu = 0
    for k in range(r.n):
        t = k * r.dt
        kc = k - 50
        if kc >= 0 and kc % 33 == 0:
            assert pipe.push_position(kc * r.dt, meas[kc, :3])          # stamped at capture
            n_cam += 1
        kc = k - 2
        if kc >= 0 and kc % 5 == 0:
            assert pipe.push_attitude(t, meas[kc, 3:])                  # stamped at reception
            n_imu += 1
        out = pipe.tick(t, ref.eval(t), dt=r.dt, hold=True)
        if k % 20 == 0:
            pipe.record_applied(t, vehicle.thrusters.pwm_to_force(out.pwm_us))
        assert np.array_equal(out.pwm_us, r.log["pwm"][k]), k
    assert n_cam == 17 and n_imu == 120
    # before the first camera fix (50 ms) there is no estimate: neutral
    assert np.all(r.log["pwm"][:50] == vehicle.thrusters.pwm_neutral_us)
    assert np.any(r.log["pwm"][60:] != vehicle.thrusters.pwm_neutral_us)


def test_the_vehicle_scenarios_fly_with_thruster_dynamics(vehicle):
    r = simulate("vehicle-worst-case", "hybrid", duration_s=1.0)
    assert r.status == "ok"
    # the thrust lags the command: over the first 0.16 s after the first command the plant's
    # thrust stays 0 (neutral until 50 ms, then the 110 ms dead time)
    assert np.all(r.log["thrust"][:155] == 0.0)
    assert np.any(r.log["thrust"][200:] != 0.0)


@pytest.mark.parametrize("body,key", [
    ("[actuation]\nlatency_s = 0.01\nlatency_p99_s = 0.005\n", "actuation.latency_p99_s"),
    ('[sensors]\nimu_stamp = "arrival"\n', "sensors.imu_stamp"),
    ("[sensors]\ncamera_rate_hz = 0.0\n", "sensors.camera_rate_hz"),
    ("[actuation]\nthruster_dynamics = 1\n", "actuation.thruster_dynamics"),
])
def test_bad_path_settings_say_what_and_where(tmp_path, body, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        _path_scenario(tmp_path, body)


def test_an_unknown_gains_set_is_refused(tmp_path):
    text = data_path("scenarios", "tracking.toml").read_text().replace("seed = 1\n", 'seed = 1\ngains = "nope"\n')
    f = tmp_path / "g.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match="gains"):
        load_scenario(f)


def test_every_vehicle_scenario_ships_a_file_and_gains_for_every_controller():
    from liva_fsw.core.constants import KINDS, VEHICLE_SCENARIOS
    from liva_fsw.core.controllers import gains_path
    for name in VEHICLE_SCENARIOS:
        sc = load_scenario(name)
        assert sc.name == name and sc.thruster_dynamics
        for kind in KINDS:
            assert gains_path(kind, scenario_gains(sc)).exists()
