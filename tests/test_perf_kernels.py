"""The fast paths of issue 13 compute what the plain paths compute: the daemon's one-call step
against push + tick, the applied-command record from PWM against the table + record, the
allocation-free plant and observer terms against the equations written out in numpy."""
from __future__ import annotations

import math

import numpy as np
import pytest

from liva_fsw.core.controllers import load_gains
from liva_fsw.core.pipeline import ControlPipeline
from liva_fsw.core.trajectory import r1
from liva_fsw.core.vehicle import load_vehicle


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


def _pipes(vehicle, kind="hybrid"):
    return (ControlPipeline(vehicle, load_gains(kind), kind, 1e-3),
            ControlPipeline(vehicle, load_gains(kind), kind, 1e-3))


@pytest.mark.parametrize("kind", ["hybrid", "pid"])
def test_step_is_push_then_tick_to_the_last_bit(vehicle, kind):
    a, b = _pipes(vehicle, kind)
    ref = r1()
    rng = np.random.default_rng(3)
    for k in range(400):
        t = k * 1e-3
        r = ref.eval(t)
        eta = r[0] + rng.normal(0, 0.02, 6)
        att_t = t
        pos_t = t - 0.0005 if k % 7 == 0 else math.nan       # fixes at their own (slower) rate
        hold = k % 50 == 0                                   # now and then a held position too
        a.push_attitude(t, eta[3:])
        if pos_t == pos_t:
            a.push_position(pos_t, eta[:3])
        if hold:
            a.push_position(t, r[0, :3])
        oa = a.tick(t, r, dt=1e-3, hold=True)
        ob = b.step(t, 1e-3, r, att_t, eta[3:].copy(), pos_t, eta[:3].copy(),
                    t if hold else math.nan, r[0, :3].copy() if hold else None, hold=True)
        assert oa.ok == ob.ok
        assert np.array_equal(oa.rows, ob.rows)
        pwm = oa.pwm_us.copy()
        a.record_applied(t, vehicle.thrusters.pwm_to_force(pwm))
        assert b.record_applied_pwm(t, pwm) == ob.ok
    assert np.array_equal(a.est.wh, b.est.wh) and np.array_equal(a.cstate, b.cstate)


def test_step_refuses_a_non_finite_sample_and_keeps_the_state(vehicle):
    a, b = _pipes(vehicle)
    r = r1().eval(0.0)
    for k in range(20):
        t = k * 1e-3
        a.step(t, 1e-3, r, t, r[0, 3:].copy(), t, r[0, :3].copy())
        b.step(t, 1e-3, r, t, r[0, 3:].copy(), t, r[0, :3].copy())
    t = 0.02
    bad = np.array([np.nan, 0.0, 0.0])
    oa = a.step(t, 1e-3, r, t, bad, t, bad)        # nothing pushed ...
    ob = b.step(t, 1e-3, r)                        # ... is the same as no sample at all
    assert np.array_equal(oa.rows, ob.rows) and np.array_equal(a.est.tb, b.est.tb)
    assert np.all(np.isfinite(oa.pwm_us))


def test_record_applied_pwm_refuses_non_finite_pwm(vehicle):
    p, _ = _pipes(vehicle)
    r = r1().eval(0.0)
    p.step(0.0, 1e-3, r, 0.0, r[0, 3:].copy(), 0.0, r[0, :3].copy())
    before = p.est.wh.copy()
    assert not p.record_applied_pwm(0.0, np.array([1500.0, np.nan, 1500, 1500, 1500, 1500]))
    assert not p.record_applied_pwm(0.0, np.full(5, 1500.0))          # wrong length
    assert np.array_equal(before, p.est.wh)


# -- the allocation-free terms against the equations in numpy ----------------------------------
def _np_nu_dot(eta, nu, v_c_n, tau, vp):
    from liva_fsw.core.kinematics import Rzyx
    M, Minv, MRB, MA, D_l, D_q, W, B, r_g, r_b, ac_sign = vp
    R = np.array(Rzyx(eta[3], eta[4], eta[5]))

    def S(a):
        return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])

    def C(Mm, v):
        Mn = Mm @ v
        Cm = np.zeros((6, 6))
        Cm[:3, 3:] = -S(Mn[:3])
        Cm[3:, :3] = -S(Mn[:3])
        Cm[3:, 3:] = -S(Mn[3:])
        return Cm @ v
    nuc = np.concatenate([R.T @ v_c_n, np.zeros(3)])
    nur = nu - nuc
    sc = np.concatenate([np.cross(nu[3:], nuc[:3]), np.zeros(3)])
    H = -C(MA, nur) - (D_l * nur + D_q * np.abs(nur) * nur) + ac_sign * (MA @ sc)   # A_c: -M_A S_c nu_c (corrected)
    th, ph = eta[4], eta[3]
    g = np.array([(W - B) * np.sin(th), -(W - B) * np.cos(th) * np.sin(ph), -(W - B) * np.cos(th) * np.cos(ph),
                  -(r_g[1] * W - r_b[1] * B) * np.cos(th) * np.cos(ph) + (r_g[2] * W - r_b[2] * B) * np.cos(th) * np.sin(ph),
                  (r_g[2] * W - r_b[2] * B) * np.sin(th) + (r_g[0] * W - r_b[0] * B) * np.cos(th) * np.cos(ph),
                  -(r_g[0] * W - r_b[0] * B) * np.cos(th) * np.sin(ph) - (r_g[1] * W - r_b[1] * B) * np.sin(th)])
    return Minv @ (-C(MRB, nu) + H - g + tau)


def test_plant_terms_match_the_equations(vehicle):
    from liva_fsw.core.kinematics import J, eta_dot
    from liva_fsw.core.model import nu_dot, rk4_step
    vp = vehicle.params.pack()
    rng = np.random.default_rng(7)
    for _ in range(50):
        eta = rng.normal(0, 0.5, 6)
        nu = rng.normal(0, 0.3, 6)
        v = rng.normal(0, 0.2, 3)
        tau = rng.normal(0, 20, 6)
        assert np.allclose(nu_dot(eta, nu, v, tau, vp), _np_nu_dot(eta, nu, v, tau, vp), rtol=1e-12, atol=1e-12)
        assert np.allclose(eta_dot(eta, nu), J(eta) @ nu, rtol=1e-13, atol=1e-14)
        dt = 1e-3
        k1e, k1n = J(eta) @ nu, _np_nu_dot(eta, nu, v, tau, vp)
        e2, n2 = eta + dt / 2 * k1e, nu + dt / 2 * k1n
        k2e, k2n = J(e2) @ n2, _np_nu_dot(e2, n2, v, tau, vp)
        e3, n3 = eta + dt / 2 * k2e, nu + dt / 2 * k2n
        k3e, k3n = J(e3) @ n3, _np_nu_dot(e3, n3, v, tau, vp)
        e4, n4 = eta + dt * k3e, nu + dt * k3n
        k4e, k4n = J(e4) @ n4, _np_nu_dot(e4, n4, v, tau, vp)
        e_ref = eta + dt / 6 * (k1e + 2 * k2e + 2 * k3e + k4e)
        n_ref = nu + dt / 6 * (k1n + 2 * k2n + 2 * k3n + k4n)
        e_new, n_new = rk4_step(eta, nu, v, tau, vp, dt)
        assert np.allclose(e_new, e_ref, rtol=1e-13, atol=1e-15) and np.allclose(n_new, n_ref, rtol=1e-12, atol=1e-14)
