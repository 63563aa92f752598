"""Metrics eq. 34-37 on signals with known integrals."""
import numpy as np
import pytest

from liva_fsw.core.metrics import iae, isci, itae, ivci, paper_metrics


def test_iae_itae_of_constant_and_ramp():
    dt = 1e-3
    t = np.arange(100000) * dt
    e = np.zeros((t.size, 6))
    e[:, 0] = 0.2
    e[:, 1] = -t * 0.01
    assert iae(t, e)[0] == pytest.approx(0.2 * 100, rel=1e-4)
    assert iae(t, e)[1] == pytest.approx(0.01 * 100 ** 2 / 2, rel=1e-3)
    assert itae(t, e)[0] == pytest.approx(0.2 * 100 ** 2 / 2, rel=1e-3)
    assert itae(t, e)[1] == pytest.approx(0.01 * 100 ** 3 / 3, rel=1e-3)


def test_isci_ivci():
    dt = 1e-3
    t = np.arange(10000) * dt          # 10 s
    u = np.zeros((t.size, 6))
    u[:, :] = 0.5
    assert isci(t, u) == pytest.approx(6 * 0.25 * 10, rel=1e-3)
    assert ivci(u) == 0.0
    u[:, 2] = 0.3 * np.sin(2 * np.pi * t / 10)    # one full period: total variation 4 A
    assert ivci(u) == pytest.approx(4 * 0.3, rel=1e-3)


def test_angle_errors_are_wrapped():
    t = np.arange(10) * 0.1
    eta = np.zeros((10, 6))
    ref = np.zeros((10, 6))
    eta[:, 5] = np.pi - 0.01
    ref[:, 5] = -np.pi + 0.01
    m = paper_metrics(t, eta, ref, np.zeros((10, 6)))
    assert m["iae"]["psi"] == pytest.approx(0.02 * 1.0, rel=1e-6)


def test_uneven_sampling_is_refused():
    with pytest.raises(ValueError):
        iae(np.array([0, 0.1, 0.3]), np.zeros((3, 6)))


# --- PWM chatter ----------------------------------------------------------------------------

from liva_fsw.core.metrics import pwm_chatter, pwm_chatter_sums, wire_samples  # noqa: E402


def test_chatter_of_a_rail_to_rail_square_wave():
    """T1 switches 1100 <-> 1900 us every 0.1 s for 10 s; T2 holds neutral: T1's total variation is
    800 us per switch, 10 switches a second; it spends all its time at a limit."""
    dt = 1e-3
    t = np.arange(10000) * dt
    p = np.full((t.size, 2), 1500.0)
    p[:, 0] = np.where((t // 0.1) % 2 == 0, 1900.0, 1100.0)
    c = pwm_chatter(t, p, 1100.0, 1900.0, ["T1", "T2"])
    n_switch = int(np.count_nonzero(np.diff(p[:, 0])))
    assert c["tv_us_per_s"]["T1"] == pytest.approx(800.0 * n_switch / t[-1])
    assert 7900 < c["tv_us_per_s"]["T1"] < 8100
    assert c["tv_us_per_s"]["T2"] == 0.0
    assert c["at_limit_share"]["T1"] == pytest.approx(1.0)
    assert c["at_limit_share"]["T2"] == 0.0
    assert c["tv_us_per_s_max"] == c["tv_us_per_s"]["T1"]
    assert c["full_swings_per_s"] == pytest.approx(c["tv_us_per_s_mean"] / 800.0)


def test_chatter_time_at_limit_uses_holding_times_on_uneven_stamps():
    # held 1900 for 0.3 s, then 1500 for 0.7 s: 30 % at the limit, whatever the sample count
    t = np.array([0.0, 0.1, 0.3, 0.5, 0.6, 1.0])
    p = np.array([1900.0, 1900.0, 1900.0 - 0.2, 1500.0, 1500.0, 1500.0])[:, None]
    c = pwm_chatter(t, p, 1100.0, 1900.0)
    assert c["at_limit_share"]["T1"] == pytest.approx(0.5)       # 0 .. 0.5 s (1899.8 is within 0.5 us)
    assert c["tv_us_per_s"]["T1"] == pytest.approx(400.0)


def test_chatter_sums_of_chunks_add_up_to_the_whole():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 3000))
    p = np.clip(1500 + np.cumsum(rng.normal(0, 30, (3000, 6)), axis=0), 1100, 1900)
    whole = pwm_chatter_sums(t, p, 1100, 1900)
    tv = np.zeros(6)
    at = np.zeros(6)
    dur = 0.0
    prev = (None, None)
    for a, b in ((0, 1000), (1000, 1001), (1001, 3000)):
        x = pwm_chatter_sums(t[a:b], p[a:b], 1100, 1900, prev_t=prev[0], prev_pwm_us=prev[1])
        tv += x[0]
        at += x[1]
        dur += x[2]
        prev = (t[b - 1], p[b - 1])
    np.testing.assert_allclose(tv, whole[0])
    np.testing.assert_allclose(at, whole[1])
    assert dur == pytest.approx(whole[2])


def test_chatter_refuses_bad_samples():
    t = np.arange(5) * 0.1
    p = np.full((5, 6), 1500.0)
    p[2, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        pwm_chatter(t, p, 1100, 1900)
    with pytest.raises(ValueError, match="decrease"):
        pwm_chatter(t[::-1], np.full((5, 6), 1500.0), 1100, 1900)
    with pytest.raises(ValueError, match="samples"):
        pwm_chatter(t, np.full((4, 6), 1500.0), 1100, 1900)


def test_wire_samples_keep_the_esc_slots():
    t = np.arange(100) * 1e-3
    p = np.arange(100, dtype=float)[:, None] + 1500
    tw, pw = wire_samples(t, p, 20)
    assert list(tw) == list(t[::20]) and pw[:, 0].tolist() == [1500, 1520, 1540, 1560, 1580]
