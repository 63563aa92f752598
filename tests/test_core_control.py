"""Estimator, controllers, observer and pipeline (eq. 15-17, 25-33)."""
import numpy as np
import pytest

from liva_fsw.core.controllers import KINDS, load_gains
from liva_fsw.core.estimator import DerivativeEstimator
from liva_fsw.core.model import DOF_NAMES
from liva_fsw.core.controllers import CS_U_APPLIED
from liva_fsw.core.estimator import WH_U
from liva_fsw.core.pipeline import OBS_NU_C_HAT, ControlPipeline
from liva_fsw.sim.plant import Plant
from liva_fsw.core.trajectory import hold, r1
from liva_fsw.core.vehicle import load_vehicle


def test_estimator_exact_for_quadratics_with_irregular_stamps():
    est = DerivativeEstimator(0.2, 0.2)
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.5e-3, 3e-3, 200))
    a = np.array([1.0, -2.0, 0.5])
    for tk in t:
        est.push(0, tk, 3.0 + a * tk + 0.5 * np.array([0.4, -1.0, 2.0]) * tk ** 2)
    tq = t[-1] + 0.01          # evaluate 10 ms after the newest sample (latency)
    y, yd, ydd, n = est.estimate(0, tq)
    assert n > 10
    assert np.allclose(ydd, [0.4, -1.0, 2.0], atol=1e-6)
    assert np.allclose(yd, a + np.array([0.4, -1.0, 2.0]) * tq, atol=1e-6)
    assert np.allclose(y, 3.0 + a * tq + 0.5 * np.array([0.4, -1.0, 2.0]) * tq ** 2, atol=1e-8)


def test_estimator_beats_finite_differences_under_noise():
    """+-0.1 m noise (sigma 0.033 m) at 1 kHz: second differences are useless, the LS window is not."""
    rng = np.random.default_rng(4)
    dt = 1e-3
    t = np.arange(3000) * dt
    y_true = np.sin(0.5 * t)
    y = y_true + rng.normal(0, 0.1 / 3, t.size)
    est = DerivativeEstimator(0.5, 0.5)
    errs = []
    for k, tk in enumerate(t):
        est.push(0, tk, [y[k], 0, 0])
        if k > 600:
            errs.append(est.estimate(0, tk)[2][0] + 0.25 * np.sin(0.5 * tk))
    fd = (y[2:] - 2 * y[1:-1] + y[:-2]) / dt ** 2
    rms_ls = np.sqrt(np.mean(np.square(errs)))
    rms_fd = np.sqrt(np.mean(np.square(fd + 0.25 * np.sin(0.5 * t[1:-1]))))
    assert rms_ls < 0.5 and rms_fd > 1e4
    assert rms_ls < rms_fd / 1e4


def test_estimator_refuses_out_of_order_samples():
    est = DerivativeEstimator(0.1, 0.1)
    assert est.push(0, 1.0, [0, 0, 0])
    assert not est.push(0, 0.5, [1, 1, 1])


def _fly(kind, ref, eta0, T, current=(0, 0, 0), dt=1e-3):
    v = load_vehicle()
    g = load_gains(kind)
    pipe = ControlPipeline(v, g, kind, dt)
    plant = Plant(v, eta0=eta0)
    plant.current_ned = np.asarray(current, float)
    errs = []
    for k in range(int(T / dt)):
        t = k * dt
        r = ref.eval(t)
        out = pipe.tick(t, r, plant.eta.copy(), dt)
        assert out.ok
        assert np.all((out.pwm_us >= 1100) & (out.pwm_us <= 1900))
        plant.step(dt, out.pwm_us)
        errs.append(plant.eta - r[0])
    return np.array(errs), pipe, plant


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_each_controller_converges_on_a_step(kind):
    target = np.array([1.0, -0.5, 0.5, 0.0, 0.0, 0.3])
    e, _, _ = _fly(kind, hold(target), np.zeros(6), 25.0)
    assert np.all(np.abs(e[-1000:, :3]) < 0.05), np.abs(e[-1000:]).max(axis=0)
    assert np.all(np.abs(e[-1000:, 3:]) < 0.05)


@pytest.mark.parametrize("kind", KINDS)
def test_each_controller_tracks_r1_with_bounded_error(kind):
    e, _, _ = _fly(kind, r1(), np.zeros(6), 15.0, current=(0.3, 0.2, 0.1))
    assert np.all(np.abs(e[:, :3]) < 0.6)
    assert np.all(np.abs(e[5000:, :3]) < 0.4)


@pytest.mark.slow
def test_observer_estimate_converges_to_the_current():
    cur = np.array([0.35, -0.25, 0.15])
    e, pipe, plant = _fly("hybrid", hold(np.zeros(6)), np.zeros(6), 30.0, current=cur)
    from liva_fsw.core.kinematics import Rzyx
    nu_c_b = Rzyx(*plant.eta[3:]).T @ cur
    nu_c_hat = pipe.observer.obs[OBS_NU_C_HAT, :3]
    assert np.allclose(nu_c_hat, nu_c_b, atol=0.03), (nu_c_hat, nu_c_b)


def test_non_finite_input_gives_neutral_and_keeps_state():
    v = load_vehicle()
    pipe = ControlPipeline(v, load_gains("hybrid"))
    for k in range(100):
        out = pipe.tick(k * 1e-3, hold(np.zeros(6)).eval(0), np.zeros(6) + 0.01 * k)
    before = pipe.cstate.copy()
    bad_ref = hold(np.zeros(6)).eval(0)
    bad_ref[0, 2] = np.nan
    out = pipe.tick(0.1, bad_ref, np.zeros(6))
    assert not out.ok
    assert np.all(out.pwm_us == v.thrusters.pwm_neutral_us)
    assert np.array_equal(pipe.cstate, before)
    assert not pipe.push_position(0.2, [np.inf, 0, 0])


def test_gains_validation():
    g = load_gains("hybrid")
    with pytest.raises(ValueError, match="outside"):
        g.set("x", K_P=-1.0)
    with pytest.raises(ValueError, match="unknown axis"):
        g.set("w", K_P=1.0)
    with pytest.raises(ValueError, match="finite"):
        g.set("z", K_D=float("nan"))
    before = g.G.copy()
    with pytest.raises(ValueError):
        g.set("x", K_P=2.0, K_I=1e9)        # one bad value: nothing changes
    assert np.array_equal(g.G, before)


def test_hybrid_is_2dof_on_positions_and_ipid_on_angles():
    from liva_fsw.core.controllers import ROW_MODE
    g = load_gains("hybrid")
    assert list(g.G[ROW_MODE]) == [2, 2, 2, 1, 1, 1]
    assert list(load_gains("pid").G[ROW_MODE]) == [0] * 6
    assert DOF_NAMES == ("x", "y", "z", "phi", "theta", "psi")


def _newest_u(pipe):
    """The command F_hat's history holds from the newest tick on."""
    e = pipe.est
    return e.wh[(e.wmeta[0] - 1) % e.wt.shape[0], WH_U]


def test_held_commands_are_what_F_hat_sees():
    """When the ESC runs slower than the loop, the command history behind F_hat holds the
    command that was really sent (record_applied) instead of every tick's proposal."""
    v = load_vehicle()
    pipe = ControlPipeline(v, load_gains("ipid"))
    ref = hold(np.array([1.0, 0, 0, 0, 0, 0])).eval(0)
    pipe.tick(0.0, ref, np.zeros(6), 1e-3)                    # applied: its own command
    first_u = _newest_u(pipe).copy()
    assert np.any(first_u != 0)
    for k in range(1, 5):
        pipe.tick(k * 1e-3, ref, np.zeros(6), 1e-3, hold=True)   # not sent: history holds
        u_k = _newest_u(pipe)
        assert np.array_equal(u_k, first_u)
    F = np.array([4.0, 4.0, -4.0, -4.0, 0.0, 0.0])            # pure surge: 4 * 4 * cos45 = 11.3 N
    pipe.record_applied(4e-3, F)
    u_rec = _newest_u(pipe).copy()
    assert np.array_equal(pipe.cstate[CS_U_APPLIED], u_rec)
    assert u_rec[0] == pytest.approx(4 * 4 * np.sqrt(0.5) / 40, rel=1e-6)
    assert np.allclose(u_rec[1:], 0, atol=1e-9)
    pipe.record_applied(3e-3, F * 2)                           # not the newest tick: ignored
    assert np.array_equal(_newest_u(pipe), u_rec)
