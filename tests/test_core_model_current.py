"""Eq. 13's A_c term against first principles (issue 10): a body carried by the water feels no
hydrodynamic force.

A neutrally buoyant body (W = B, r_g = r_b = 0) moving exactly with a constant 0.5 m/s NED
current while it yaws at 0.5 rad/s has nu_r = (0, 0, 0, omega): its NED velocity stays the
current's, so in the body frame nu_lin_dot = -omega x nu_c^b (the frame turns under a constant
vector), and M_A nu_r_dot = 0.  With A_c nu_r = -M_A S_c(omega) nu_c^b (the corrected sign) eq. 13
gives exactly that; with the paper's printed sign v_dot is off by 2 M_A/(m + M_A) * 0.25 m/s^2.
"""
from dataclasses import replace

import numpy as np
import pytest

from liva_fsw.core.kinematics import Rzyx
from liva_fsw.core.model import RigidBodyParams, current_body, damping_times, hydro_force, nu_dot, rk4_step
from liva_fsw.core.observer import observer_gains, observer_step
from liva_fsw.core.vehicle import load_vehicle

V_C_NED = np.array([0.5, 0.0, 0.0])     # m/s, constant
R_YAW = 0.5                             # rad/s


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


def _neutral(params: RigidBodyParams, paper: bool = False) -> RigidBodyParams:
    return replace(params, buoyancy_n=params.weight_n, r_g_m=np.zeros(3), r_b_m=np.zeros(3), paper_ac_sign=paper)


def _carried(psi: float):
    """(eta, nu) of the body moving with the water at heading psi, yawing at R_YAW."""
    eta = np.array([0.0, 0.0, 0.0, 0.0, 0.0, psi])
    nu = np.zeros(6)
    nu[:3] = Rzyx(0.0, 0.0, psi).T @ V_C_NED
    nu[5] = R_YAW
    return eta, nu


def _yaw_hold(vp) -> np.ndarray:
    """The yaw torque that cancels the yaw damping at R_YAW (so the rate stays constant)."""
    tau = np.zeros(6)
    tau[5] = damping_times(vp[4], vp[5], np.array([0, 0, 0, 0, 0, R_YAW]))[5]
    return tau


def test_the_default_is_the_corrected_sign(vehicle):
    assert vehicle.params.paper_ac_sign is False
    assert vehicle.params.pack()[-1] == -1.0
    assert replace(vehicle.params, paper_ac_sign=True).pack()[-1] == 1.0


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.1])
def test_a_body_carried_by_the_current_feels_no_hydrodynamic_force(vehicle, psi):
    p = _neutral(vehicle.params)
    vp = p.pack()
    eta, nu = _carried(psi)
    nd = nu_dot(eta, nu, V_C_NED, _yaw_hold(vp), vp)
    nu_c_b = current_body(eta, V_C_NED)
    expect = -np.cross(nu[3:], nu_c_b[:3])                      # nu_lin_dot = -omega x nu_c^b
    assert np.allclose(nd[:3], expect, rtol=0, atol=1e-12)
    assert np.allclose(nd[3:], 0.0, atol=1e-12)
    # the hydrodynamic force on the body is zero: the rigid body's own equation balances
    m = p.mass_kg
    rigid = m * nd[:3] + m * np.cross(nu[3:], nu[:3])           # M_RB nu_dot + C_RB(nu) nu, linear part
    assert np.allclose(rigid, 0.0, atol=1e-11)
    # and M_A nu_r_dot = 0 (nu_c_dot = -S_c nu_c^b): what remains of tau_H is the A_c term alone
    nur = nu - nu_c_b
    H = hydro_force(vp[3], vp[4], vp[5], nur, nu[3:].copy(), nu_c_b, vp[-1])
    assert np.allclose(H[:3] - vp[3][:3, :3] @ (-np.cross(nu[3:], nu_c_b[:3])), 0.0, atol=1e-12)


def test_the_papers_sign_is_off_by_a_quarter_metre_per_second_squared(vehicle):
    """psi = 0: omega x nu_c^b = (0, 0.25, 0), so v_dot must be -0.25 m/s^2."""
    p = _neutral(vehicle.params, paper=True)
    vp = p.pack()
    eta, nu = _carried(0.0)
    nd = nu_dot(eta, nu, V_C_NED, _yaw_hold(vp), vp)
    m, ma = p.mass_kg, -p.added_mass[1]
    assert nd[1] == pytest.approx(-0.25 * (m - ma) / (m + ma), abs=1e-12)
    err = nd[1] - (-0.25)
    assert err == pytest.approx(2 * ma / (m + ma) * 0.25, abs=1e-12)
    assert err > 0.25                                            # 0.2545 m/s^2 with Table 1's Y_vdot


@pytest.mark.parametrize("paper", [False, True])
def test_integrated_the_body_keeps_the_currents_ned_velocity(vehicle, paper):
    """10 s of RK4 at 1 kHz: the corrected model keeps NED velocity = current and position =
    current x t; the paper's sign drifts the body across the stream."""
    p = _neutral(vehicle.params, paper=paper)
    vp = p.pack()
    eta, nu = _carried(0.3)
    tau = _yaw_hold(vp)
    T, dt = 10.0, 1e-3
    for _ in range(int(T / dt)):
        eta, nu = rk4_step(eta, nu, V_C_NED, tau, vp, dt)
    v_ned = Rzyx(*eta[3:]) @ nu[:3]
    if not paper:
        assert np.allclose(v_ned, V_C_NED, atol=1e-9)
        assert np.allclose(eta[:3], V_C_NED * T, atol=1e-8)
        assert eta[5] == pytest.approx(0.3 + R_YAW * T, abs=1e-9)
    else:
        assert np.linalg.norm(v_ned - V_C_NED) > 0.05
        assert np.linalg.norm(eta[:3] - V_C_NED * T) > 0.2


@pytest.mark.parametrize("paper", [False, True])
def test_the_observer_rests_on_the_true_current(vehicle, paper):
    """Eq. 15-17 fed the carried body's exact state, started at the truth (nu_hat = nu,
    nu_c_hat = nu_c^b): with the corrected A_c in eq. 17 it stays there; with the paper's sign
    in the observer (the plant corrected) the estimates leave the truth."""
    truth = _neutral(vehicle.params).pack()
    vp_obs = _neutral(vehicle.params, paper=paper).pack()
    K1, K2 = observer_gains(vp_obs)
    eta, nu = _carried(0.0)
    tau = _yaw_hold(truth)
    nu_hat = nu.copy()
    nu_c_hat = current_body(eta, V_C_NED).copy()
    dt = 1e-3
    for _ in range(2000):
        observer_step(dt, eta, nu, tau, nu_hat, nu_c_hat, K1, K2, vp_obs)
        eta, nu = rk4_step(eta, nu, V_C_NED, tau, truth, dt)
    true_c = current_body(eta, V_C_NED)
    err = np.linalg.norm(nu_c_hat[:3] - true_c[:3])
    if not paper:
        assert err < 2e-3                  # explicit Euler at 1 kHz: O(dt) only
    else:
        assert err > 0.02


def test_the_option_from_the_vehicle_file_and_a_scenario(tmp_path, vehicle):
    from liva_fsw.core.config import data_path
    from liva_fsw.sim.scenarios import load_scenario, realise
    from liva_fsw.sim.runner import with_scenario_model
    text = data_path("vehicle.toml").read_text().replace("paper_ac_sign = false", "paper_ac_sign = true")
    text = text.replace('calibration = "thrusters.toml"', f'calibration = "{data_path("thrusters.toml")}"')
    vf = tmp_path / "vehicle.toml"
    vf.write_text(text)
    assert load_vehicle(vf).params.paper_ac_sign is True
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("paper_ac_sign = true", 'paper_ac_sign = "yes"'))
    with pytest.raises(Exception, match="paper_ac_sign"):
        load_vehicle(bad)
    sc_text = data_path("scenarios", "tracking.toml").read_text() + "\n[model]\npaper_ac_sign = true\n"
    sf = tmp_path / "tracking-paper-ac.toml"
    sf.write_text(sc_text)
    sc = load_scenario(sf)
    assert sc.paper_ac_sign is True
    assert load_scenario("tracking").paper_ac_sign is None
    rl = realise(sc, vehicle.params, vehicle.thruster_names, np.zeros(6), duration_s=0.01)
    assert rl.plant_params.paper_ac_sign is True
    assert with_scenario_model(vehicle, sc).params.paper_ac_sign is True
    assert with_scenario_model(vehicle, load_scenario("tracking")) is vehicle
