"""The pool-sized r1 and r2: the paper's x-y path and yaw, a climb the shipped pool's down-looking
camera can follow (1.0-3.0 m above the floor markers, docs/camera.md)."""
import numpy as np
import pytest

from liva_fsw.core import constants as C
from liva_fsw.core.kinematics import Rzyx
from liva_fsw.core.trajectory import reference


T = np.linspace(0.0, 100.0, 2001)


def _eval(name):
    ref = reference(name)
    return np.array([ref.eval(t) for t in T])          # (n, 3, 6)


@pytest.mark.parametrize("pool,paper", [("r1-pool", "r1"), ("r2-pool", "r2")])
def test_same_xy_path_and_yaw_as_the_paper(pool, paper):
    a, b = _eval(pool), _eval(paper)
    for j in (0, 1, 3, 4, 5):
        np.testing.assert_allclose(a[:, :, j], b[:, :, j], atol=1e-12)
    assert reference(pool).name == pool and pool in C.REFERENCES and pool in C.TRAJECTORIES


@pytest.mark.parametrize("name", ["r1-pool", "r2-pool"])
def test_climb_is_smooth_monotone_and_consistent(name):
    r = _eval(name)
    z, zd, zdd = r[:, 0, 2], r[:, 1, 2], r[:, 2, 2]
    assert z[0] == pytest.approx(-0.5) and z[-1] == pytest.approx(-1.7)
    assert np.all(np.diff(z) <= 1e-12)                   # a climb (z is down)
    assert zd[0] == pytest.approx(0.0, abs=1e-12) and zd[-1] == pytest.approx(0.0, abs=1e-12)
    dt = T[1] - T[0]
    np.testing.assert_allclose(np.gradient(z, dt)[2:-2], zd[2:-2], atol=1e-5)
    np.testing.assert_allclose(np.gradient(zd, dt)[2:-2], zdd[2:-2], atol=1e-5)


@pytest.mark.parametrize("name", ["r1-pool", "r2-pool"])
def test_camera_stays_in_its_working_range_over_the_shipped_pool(name):
    """Camera centre (the shipped mount, roll/pitch up to the worst case's 5 deg initial error)
    between 1.0 and 3.0 m above the shipped map's floor, with 0.2 m to spare, over the whole 100 s;
    and the x-y path inside the pool's marker field."""
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.pool_map import load_map
    cam, pool = load_camera(), load_map()
    r = _eval(name)[:, 0]
    heights = []
    for tilt in (0.0, np.radians(5.0)):
        for eta in r:
            R = Rzyx(tilt, tilt, eta[5])
            c = eta[:3] + R @ cam.mount_position
            heights.append(pool.pool.floor_z - c[2])
    h = np.array(heights)
    assert h.min() >= 1.0 + 0.2 and h.max() <= 3.0 - 0.2, (h.min(), h.max())
    xs = [m.position[:2] for m in pool.markers.values() if abs(m.position[2] - pool.pool.floor_z) < 1e-9]
    lim = np.max(np.abs(xs))
    assert np.max(np.abs(r[:, :2])) < lim
    assert np.min(r[:, 2]) > pool.pool.surface_z + 0.5                 # well under the surface
