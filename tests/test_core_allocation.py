"""Thrust allocation (eq. 19-24)."""
import numpy as np
import pytest

from liva_fsw.core.allocation import Allocator, configuration_matrix
from liva_fsw.core.config import ConfigError
from liva_fsw.core.vehicle import load_vehicle


@pytest.fixture()
def alloc():
    return load_vehicle().allocator


@pytest.fixture()
def alloc_full():
    """The shipped vehicle's allocator with every group allowed its whole range (share 1)."""
    a = load_vehicle().allocator
    a.set_share(np.ones(len(a.groups)))
    return a


def _old_allocate(tau, Pinv, lo, hi, groups):
    """The allocator before shares (a reference implementation in plain numpy)."""
    F = np.zeros(Pinv.shape[0])
    for g in groups:
        tg = np.zeros(6)
        tg[g] = tau[g]
        Fg = Pinv @ tg
        s = 1.0
        for i, f in enumerate(Fg):
            if f > 1e-12:
                s = min(s, (hi[i] - F[i]) / f)
            elif f < -1e-12:
                s = min(s, (lo[i] - F[i]) / f)
        F = np.clip(F + max(s, 0.0) * Fg, lo, hi)
    return F


def test_eq24_column_of_T1():
    v = load_vehicle()
    lx, ly = v.positions_m[0, 0], v.positions_m[0, 1]
    c = s = np.sqrt(0.5)
    expected = [c, -s, 0, s * -0.004, c * -0.004, -s * lx - c * ly]
    assert np.allclose(v.P[:, 0], expected)


def test_P_invertible_and_round_trip(alloc_full):
    rng = np.random.default_rng(1)
    for _ in range(50):
        tau = rng.uniform(-1, 1, 6) * np.array([20, 20, 20, 1, 0.1, 5])
        F, sat = alloc_full.allocate(tau)
        assert not sat.any()
        assert np.allclose(alloc_full.wrench(F), tau, atol=1e-9)
        assert np.allclose(F, alloc_full.Pinv @ tau, atol=1e-12)     # F_T = P^-1 tau, eq. (21)


def test_unsaturated_results_unchanged_by_the_priority_order(alloc_full):
    """Nothing saturates: the new order (and any order) gives P^-1 tau, the old allocator's result."""
    rng = np.random.default_rng(7)
    old_groups = [[2, 3], [5], [0, 1], [4]]            # the previous vehicle file's order
    for _ in range(100):
        tau = rng.uniform(-1, 1, 6) * np.array([20, 20, 20, 1, 0.1, 5])
        F, _ = alloc_full.allocate(tau)
        ref = _old_allocate(tau, alloc_full.Pinv, alloc_full.lo, alloc_full.hi, old_groups)
        assert np.allclose(F, ref, atol=1e-12)


def test_shipped_vehicle_unsaturated_without_pitch_demand_is_P_inverse(alloc):
    """The shipped share (pitch 0) changes nothing for a demand without pitch that fits."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        tau = rng.uniform(-1, 1, 6) * np.array([20, 20, 20, 1, 0.0, 5])
        F, sat = alloc.allocate(tau)
        assert not sat.any()
        assert np.allclose(F, alloc.Pinv @ tau, atol=1e-12)


def test_shipped_priority_weak_axes_last(alloc):
    from liva_fsw.core.constants import DOF_NAMES
    names = [[DOF_NAMES[a] for a in g] for g in alloc.groups]
    top = {a for g in names[:3] for a in g}
    assert top == {"x", "y", "z", "psi"} and names[3:] == [["phi"], ["theta"]]
    assert alloc.share[-1] == 0.0 and np.all(alloc.share[:-1] == 1.0)


def test_limits_never_exceeded(alloc):
    rng = np.random.default_rng(2)
    for _ in range(200):
        tau = rng.normal(size=6) * np.array([200, 200, 200, 20, 5, 50])
        F, _ = alloc.allocate(tau)
        assert np.all(F <= alloc.hi + 1e-9) and np.all(F >= alloc.lo - 1e-9)


def test_saturation_keeps_direction_within_each_group(alloc):
    tau = np.array([300.0, 100.0, 0.0, 0.0, 0.0, 0.0])     # beyond the 113 N surge capacity
    F, sat = alloc.allocate(tau)
    got = alloc.wrench(F)
    assert sat[0] and sat[1]
    # x and y shortened by the same factor: the direction of the demand is kept
    k = got[0] / tau[0]
    assert 0 < k < 1 and got[1] == pytest.approx(k * tau[1], rel=1e-9)
    assert np.allclose(got[2:], 0, atol=1e-9)


def test_priority_protects_higher_groups(alloc_full):
    """A huge pitch demand (lowest priority) does not take thrust from depth, roll, yaw or x/y."""
    tau = np.array([10.0, -5.0, 20.0, 1.0, 50.0, 2.0])
    F, sat = alloc_full.allocate(tau)
    got = alloc_full.wrench(F)
    assert np.allclose(got[[0, 1, 2, 3, 5]], tau[[0, 1, 2, 3, 5]], atol=1e-9)
    assert sat[4] and not sat[[0, 1, 2, 3, 5]].any()
    assert 0 < got[4] < tau[4]
    assert np.any(np.isclose(F, alloc_full.hi) | np.isclose(F, alloc_full.lo))   # pitch took the room left


def test_weak_axes_never_take_capacity_at_saturation(alloc_full):
    """x, y, z, psi saturated: a roll or pitch demand adds nothing to them and gets only what is left;
    the wrench on x, y, z, psi is the same with and without the weak axes' demand."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        strong = rng.normal(size=6) * np.array([150, 150, 100, 0, 0, 40])
        strong[[3, 4]] = 0.0
        weak = strong.copy()
        weak[3], weak[4] = rng.normal() * 10, rng.normal() * 2
        F0, sat0 = alloc_full.allocate(strong)
        F1, sat1 = alloc_full.allocate(weak)
        w0, w1 = alloc_full.wrench(F0), alloc_full.wrench(F1)
        assert np.allclose(w1[[0, 1, 2, 5]], w0[[0, 1, 2, 5]], atol=1e-9)
        assert np.all(F1 <= alloc_full.hi + 1e-9) and np.all(F1 >= alloc_full.lo - 1e-9)
        assert np.array_equal(sat1[[0, 1, 2, 5]], sat0[[0, 1, 2, 5]])
        for ax in (3, 4):                                # shortened, never reversed or amplified
            assert -1e-9 <= w1[ax] / weak[ax] <= 1.0 + 1e-9
        if sat0[[0, 1, 5]].any():
            assert sat1[4] or abs(w1[4] - weak[4]) < 1e-9


def test_depth_before_yaw_before_xy_at_saturation(alloc_full):
    tau = np.array([200.0, 0.0, 60.0, 0.0, 0.0, 30.0])    # x-y beyond capacity
    F, sat = alloc_full.allocate(tau)
    got = alloc_full.wrench(F)
    assert got[2] == pytest.approx(60.0, abs=1e-9) and got[5] == pytest.approx(30.0, abs=1e-9)
    assert sat[0] and not sat[2] and not sat[5]
    assert 0 < got[0] < 113.2 - 1e-3
    tau = np.array([200.0, 0.0, 60.0, 0.0, 0.0, 60.0])    # yaw beyond capacity too: x gets nothing left
    F, sat = alloc_full.allocate(tau)
    got = alloc_full.wrench(F)
    assert sat[5] and sat[0] and got[2] == pytest.approx(60.0, abs=1e-9)
    assert 30.0 < got[5] < 39.7 and abs(got[0]) < 1e-9


def test_share_bounds_what_a_group_spends(alloc_full):
    """A group with share c moves no thruster by more than c x its range; share 0 leaves its axis alone."""
    n = len(alloc_full.groups)
    tau = np.array([20.0, 10.0, 5.0, 0.5, 3.0, 1.0])
    base, _ = alloc_full.allocate(tau * np.array([1, 1, 1, 1, 0, 1]))
    for c in (0.0, 0.05, 0.25):
        alloc_full.set_share([1.0] * (n - 1) + [c])
        F, sat = alloc_full.allocate(tau)
        assert np.all(np.abs(F - base) <= c * 40.0 + 1e-9)
        got = alloc_full.wrench(F)
        assert np.allclose(got[[0, 1, 2, 3, 5]], tau[[0, 1, 2, 3, 5]], atol=1e-9)
        assert sat[4]
        if c == 0.0:
            assert np.allclose(F, base, atol=1e-12) and abs(got[4]) < 1e-9
        else:
            assert 0 < got[4] < tau[4] and np.isclose(np.max(np.abs(F - base)), c * 40.0)
    alloc_full.set_share([1.0] * n)
    F, sat = alloc_full.allocate(np.array([0, 0, 0, 0, 0.3, 0.0]))     # fits: no share in the way
    assert not sat.any()


def test_share_is_validated(tmp_path):
    from liva_fsw.core.config import ConfigError
    src = load_vehicle().path.read_text()
    (tmp_path / "thrusters.toml").write_text((load_vehicle().path.parent / "thrusters.toml").read_text())
    for bad, match in (("share = [1.0, 1.0, 1.0, 0.0]", "share"), ("share = [1.0, 1.0, 1.0, 1.0, 1.5]", "share"),
                       ('share = [1.0, 1.0, 1.0, 1.0, "x"]', "share")):
        p = tmp_path / "vehicle.toml"
        p.write_text(src.replace("share = [1.0, 1.0, 1.0, 1.0, 0.0]", bad))
        with pytest.raises(ConfigError, match=match):
            load_vehicle(p)
    p.write_text(src.replace("share = [1.0, 1.0, 1.0, 1.0, 0.0]\n", ""))
    assert np.all(load_vehicle(p).allocator.share == 1.0)         # optional: every group its whole range


def test_allocate_kernel_allocates_nothing():
    """The compiled kernel works in the caller's arrays (the tick's scratch rows): 1000 calls from
    compiled code make no more NRT allocations than one (numba's own allocation counters)."""
    from numba import njit
    from numba.core.runtime import _nrt_python, rtsys
    from liva_fsw.core.allocation import allocate_kernel

    @njit
    def loop(n, tau, Pinv, lo, hi, goa, ng, gl, F, sat, scr):
        for _ in range(n):
            allocate_kernel(tau, Pinv, lo, hi, goa, ng, gl, F, sat, scr)

    a = load_vehicle().allocator
    tau = np.array([300.0, 50.0, 100.0, 3.0, 1.0, 30.0])         # saturating: every branch taken
    args = (tau, a.Pinv, a.lo, a.hi, a.group_of_axis, len(a.groups), a.glim, np.zeros(6), np.zeros(6),
            np.zeros(6))
    was = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()
    try:
        loop(1, *args)
        s0 = rtsys.get_allocation_stats()
        loop(1, *args)
        s1 = rtsys.get_allocation_stats()
        loop(1000, *args)
        s2 = rtsys.get_allocation_stats()
    finally:
        if not was:
            _nrt_python.memsys_disable_stats()
    assert s2.alloc - s1.alloc == s1.alloc - s0.alloc         # only the call's boxing, not per iteration


def test_reduced_capacity(alloc):
    alloc.set_capacity([0.25, 1, 1, 1, 1, 1])
    assert alloc.hi[0] == pytest.approx(10.0) and alloc.lo[0] == pytest.approx(-10.0)
    F, _ = alloc.allocate(np.array([60.0, 0, 0, 0, 0, 0]))
    assert -10 - 1e-9 <= F[0] <= 10 + 1e-9


def test_failed_thruster_gets_no_demand_and_high_priority_axes_hold(alloc):
    alloc.set_capacity([0, 1, 1, 1, 1, 1])
    tau = np.array([5.0, 2.0, 10.0, 0.5, 0.0, 1.0])
    F, _ = alloc.allocate(tau)
    assert F[0] == 0.0
    got = alloc.wrench(F)
    # depth and roll (top priority) are achieved exactly with the five thrusters left
    assert got[2] == pytest.approx(tau[2], abs=1e-6) and got[3] == pytest.approx(tau[3], abs=1e-6)


def test_singular_geometry_is_refused(tmp_path):
    """All four horizontals at one height make P rank 5: the vehicle file is rejected."""
    src = load_vehicle().path.read_text()
    bad = src.replace("position_m = [-0.20, -0.15, 0.004]", "position_m = [-0.20, -0.15, -0.004]") \
             .replace("position_m = [-0.20, 0.15, 0.004]", "position_m = [-0.20, 0.15, -0.004]")
    p = tmp_path / "vehicle.toml"
    p.write_text(bad)
    (tmp_path / "thrusters.toml").write_text((load_vehicle().path.parent / "thrusters.toml").read_text())
    with pytest.raises(ConfigError, match="invertible"):
        load_vehicle(p)


def test_configuration_matrix_shape():
    P = configuration_matrix(np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 0, 2.0]]))
    assert P.shape == (6, 2) and np.allclose(P[:3, 1], [0, 0, 1])
