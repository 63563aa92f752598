"""ControlPipeline.defer_applied_pwm (the daemon's Output): the applied PWM recorded at the start
of the next step's compiled call gives, bit for bit, what record_applied_pwm right after the send
gives, through resets, controller resets, thrust-model changes, non-finite PWM and two sends
between ticks (the neutral confirmation), with and without the thrusters' model."""
from __future__ import annotations

import math

import numpy as np
import pytest

from liva_fsw.core.controllers import load_gains
from liva_fsw.core.pipeline import ControlPipeline
from liva_fsw.core.trajectory import r1
from liva_fsw.core.vehicle import load_vehicle


def _state(p: ControlPipeline) -> list[np.ndarray]:
    e = p.est
    return [np.array(a, copy=True) for a in (e.tb, e.yb, e.meta, e.es, e.wt, e.wh, e.wmeta, e.tr_x, e.tr_t,
                                             e.tr_f, e.tr_meta, p.cstate, p.observer.obs, p.out)]


@pytest.mark.parametrize("model", [False, True])
def test_deferred_record_equals_the_immediate_one_bit_for_bit(model):
    v = load_vehicle()
    ref = r1()
    now_ = ControlPipeline(v, load_gains("hybrid", scenario="vehicle"), "hybrid", 1e-3)
    later = ControlPipeline(v, load_gains("hybrid", scenario="vehicle"), "hybrid", 1e-3)
    if model:
        for p in (now_, later):
            p.set_thrust_model(v.thrusters.dynamics, 0.004)
    rng = np.random.default_rng(3)
    z = np.zeros(3)
    events = 0
    for k in range(3000):
        t = k * 1e-3
        r = np.ascontiguousarray(ref.eval(t))
        eta = r[0] + rng.normal(0, 0.01, 6)
        att = eta[3:].copy() if k % 5 == 0 else None       # the IMU at 200 Hz, the camera at 30 fps
        pos = eta[:3].copy() if k % 33 == 0 else None
        outs = []
        for p in (now_, later):
            outs.append(p.step(t, 1e-3, r, t if att is not None else math.nan, att,
                               t if pos is not None else math.nan, pos, hold=True))
        assert outs[0].ok == outs[1].ok
        assert np.array_equal(outs[0].rows, outs[1].rows, equal_nan=True), k
        if k % 20 == 0 or k % 7 == 3:                         # a 50 Hz board, and some odd sends
            pwm = outs[0].pwm_us.copy()
            if k == 1500:
                pwm[2] = np.nan                               # refused by both, changes nothing
            now_.record_applied_pwm(t, pwm)
            later.defer_applied_pwm(t, pwm)
            if k % 600 == 0:                                  # a second send before the next tick
                pwm2 = np.full(6, 1500.0)
                now_.record_applied_pwm(t, pwm2)
                later.defer_applied_pwm(t, pwm2)
        if k in (700, 1800):                                  # between ticks: the daemon's resets
            events += 1
            now_.reset_controller() if k == 700 else now_.reset(t, eta)
            later.reset_controller() if k == 700 else later.reset(t, eta)
        if k == 2400 and model:
            now_.set_thrust_model(v.thrusters.dynamics, 0.01)
            later.set_thrust_model(v.thrusters.dynamics, 0.01)
    later.flush_applied()
    for a, b in zip(_state(now_), _state(later)):
        assert np.array_equal(a, b, equal_nan=True)
    assert events == 2


def test_a_held_record_is_done_before_anything_reads_or_changes_its_state():
    v = load_vehicle()
    p = ControlPipeline(v, load_gains("hybrid"), "hybrid", 1e-3)
    r = np.zeros((3, 6))
    p.step(0.0, 1e-3, r, 0.0, np.zeros(3), 0.0, np.zeros(3), hold=True)
    p.defer_applied_pwm(0.0, np.full(6, 1700.0))
    assert p._rec_t == 0.0
    p.controller()                                            # a reader: the record is done first
    assert math.isnan(p._rec_t)
    p.defer_applied_pwm(0.0, np.full(6, 1700.0))
    p.push_attitude(0.001, np.zeros(3))                       # a push would move the window's newest slot
    assert math.isnan(p._rec_t)
    p.defer_applied_pwm(0.0, np.zeros(5))                     # a wrong shape is ignored, like record_applied_pwm's
    assert math.isnan(p._rec_t)


def test_the_arena_step_equals_the_tuple_entry_points_bit_for_bit():
    """step() (the arena kernel, _step_a) against push_* + tick() + record_applied_pwm (the plain
    tuple kernels) on the same samples; and the named tuples' arrays are views of the arena."""
    v = load_vehicle()
    ref = r1()
    a = ControlPipeline(v, load_gains("hybrid"), "hybrid", 1e-3)
    b = ControlPipeline(v, load_gains("hybrid"), "hybrid", 1e-3)
    for arr in (*a.est, a.observer.obs, a.observer.K1, a.cstate, a.out, a.thr.thrust_n, *a.vp[:6]):
        assert np.shares_memory(arr, a._F) or np.shares_memory(arr, a._I)
    rng = np.random.default_rng(5)
    for k in range(2000):
        t = k * 1e-3
        r = np.ascontiguousarray(ref.eval(t))
        eta = r[0] + rng.normal(0, 0.01, 6)
        att, pos = eta[3:].copy(), eta[:3].copy()
        oa = a.step(t, 1e-3, r, t, att, t if k % 33 == 0 else math.nan, pos if k % 33 == 0 else None, hold=True)
        b.push_attitude(t, att)
        if k % 33 == 0:
            b.push_position(t, pos)
        ob = b.tick(t, r, dt=1e-3, hold=True)
        assert oa.ok == ob.ok and np.array_equal(oa.rows, ob.rows, equal_nan=True), k
        if k % 20 == 0:
            a.defer_applied_pwm(t, oa.pwm_us)
            b.record_applied_pwm(t, ob.pwm_us)
