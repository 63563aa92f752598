"""MarkerPoseSolver on rendered frames: accurate fixes, and "no fix" with the reason for frames
with no markers, one marker, markers not in the map, corrupt or empty frames, bad reprojection,
impossible jumps; outlier markers are rejected."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from liva_fsw.drivers.frames import Frame
from liva_fsw.drivers.pose_solver import MapperParams, MarkerPoseSolver
from liva_fsw.sim.pool_camera import Renderer, SimCameraConfig, TexturedPlane
from test_camera_common import camera, render_eta, small_map

POSES = [
    [0.1, -0.2, -0.4, 0.0, 0.0, 0.2],       # 1.5 m above the floor
    [0.3, 0.3, 0.0, 0.05, -0.03, 1.0],      # 1.0 m, rolled, pitched, yawed
    [0.0, 0.0, -1.9, 0.0, 0.0, 0.0],        # 3.0 m
    [-0.6, 0.4, -1.0, -0.08, 0.06, -2.5],   # 2.1 m
]


def solver(**kw):
    return MarkerPoseSolver(camera(), small_map(), MapperParams(**kw))


def visible_ids(img):
    _, ids, _ = cv2.aruco.ArucoDetector(small_map().aruco_dictionary()).detectMarkers(img)
    return [] if ids is None else [int(i) for i in np.asarray(ids).reshape(-1)]


@pytest.mark.parametrize("eta", POSES)
def test_fix_matches_truth(eta):
    f = render_eta(eta, seed=7)
    res = solver().solve(f)
    assert res.reason is None, res.reason
    fix = res.fix
    assert np.linalg.norm(fix.xyz - f.truth[:3]) < 0.02
    d = (fix.euler - f.truth[3:] + np.pi) % (2 * np.pi) - np.pi
    assert np.max(np.abs(np.degrees(d))) < 0.5
    assert fix.t == f.t                            # the capture time, not the processing time
    q = fix.quality
    assert q["markers_used"] >= 2 and q["reproj_rms_px"] < 1.0 and 0.9 < q["range_m"] < 3.5
    C = fix.covariance
    assert C.shape == (3, 3) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    # the reported 1-sigma is in the millimetre-to-centimetre band, not 0 and not metres
    assert 1e-4 < max(q["sigma_xyz_m"]) < 0.02


def test_colour_frame_is_accepted():
    f = render_eta(POSES[0])
    bgr = Frame(f.t, cv2.cvtColor(f.image, cv2.COLOR_GRAY2BGR), truth=f.truth)
    res = solver().solve(bgr)
    assert res.fix is not None and np.linalg.norm(res.fix.xyz - f.truth[:3]) < 0.02


def test_no_markers():
    cam = camera()
    plain = TexturedPlane(np.array([-5.0, -5.0, 1.1]), np.eye(3)[0], np.eye(3)[1], 0.01,
                          np.full((1000, 1000), 180, np.float32), np.array([0, 0, -1.0]))
    rend = Renderer(cam, [plain], SimCameraConfig())
    from liva_fsw.sim.pool_camera import camera_pose
    R, p = camera_pose(np.zeros(6), cam)
    res = solver().solve(Frame(1.0, rend.render(R, p)))
    assert res.fix is None and res.reason == "no markers detected"


def test_blackout_frame_has_no_fix():
    cam = camera()
    from liva_fsw.sim.pool_camera import camera_pose, pool_planes
    R, p = camera_pose(np.array(POSES[0]), cam)
    img = Renderer(cam, pool_planes(small_map()), SimCameraConfig(read_noise=0.5)).render(R, p, blackout=True)
    res = solver().solve(Frame(0.0, img))
    assert res.fix is None and res.reason in ("nothing visible: the frame has no contrast", "no markers detected")


def test_one_marker_gives_no_fix_by_default_and_a_checked_fix_when_allowed():
    eta = [0.25, 0.25, 0.2, 0.1, 0.05, 0.3]        # 0.8 m above the floor, one marker in view
    f = render_eta(eta, seed=2)
    ids = visible_ids(f.image)
    assert len(ids) == 1
    res = solver().solve(f)
    assert res.fix is None and res.reason == "too few markers: 1 in the map, need 2"
    res1 = solver(min_markers=1).solve(f)
    assert res1.fix is not None, res1.reason
    assert np.linalg.norm(res1.fix.xyz - f.truth[:3]) < 0.03
    assert res1.fix.quality["markers_used"] == 1


def test_single_marker_ambiguity_is_refused():
    # looking straight down at one marker from 2 m: the two IPPE solutions reproject alike
    m = small_map()
    only = dataclasses.replace(m, markers={9: m.markers[9]})
    eta = np.array([m.markers[9].position[0] - 0.15, m.markers[9].position[1], -0.9, 0, 0, 0])
    f = render_eta(eta, seed=4)
    res = MarkerPoseSolver(camera(), only, MapperParams(min_markers=1, ambiguity_ratio=50.0)).solve(f)
    assert res.fix is None and res.reason.startswith("ambiguous single-marker pose"), res.reason


def test_markers_not_in_the_map():
    f = render_eta(POSES[0])
    other = small_map(first_id=500)                # same layout, ids 500...: none of the visible ones
    res = MarkerPoseSolver(camera(), other).solve(f)
    assert res.fix is None and res.reason.startswith("markers not in the map (ids [")
    assert set(res.detail["unknown_ids"]) == set(visible_ids(f.image))


def test_unknown_markers_are_ignored_when_enough_are_known():
    f = render_eta(POSES[0])
    m = small_map()
    ids = visible_ids(f.image)
    assert len(ids) >= 4
    partial = dataclasses.replace(m, markers={k: v for k, v in m.markers.items() if k not in ids[:2]})
    res = MarkerPoseSolver(camera(), partial).solve(f)
    assert res.fix is not None and sorted(res.fix.quality["unknown_ids"]) == sorted(ids[:2])
    assert np.linalg.norm(res.fix.xyz - f.truth[:3]) < 0.02


def test_a_moved_marker_is_an_outlier_not_an_error():
    f = render_eta(POSES[0])
    m = small_map()
    bad = visible_ids(f.image)[1]
    moved = dict(m.markers)
    moved[bad] = dataclasses.replace(m.markers[bad], position=m.markers[bad].position + np.array([0.4, 0.0, 0.0]))
    res = MarkerPoseSolver(camera(), dataclasses.replace(m, markers=moved)).solve(f)
    assert res.fix is not None
    assert res.fix.quality["outlier_ids"] == [bad]
    assert np.linalg.norm(res.fix.xyz - f.truth[:3]) < 0.02


@pytest.mark.parametrize("image, words", [
    (None, "corrupt frame: the camera delivered no image"),
    (np.zeros((0, 0), np.uint8), "corrupt frame: empty image"),
    (np.zeros((480, 640), np.float32), "corrupt frame: pixel type float32"),
    (np.zeros((480, 640, 2), np.uint8), "corrupt frame: image shape"),
    (np.full((480, 640), 77, np.uint8), "nothing visible"),
    (np.random.default_rng(0).integers(0, 255, (240, 320), dtype=np.uint8), "frame size 320x240 does not match"),
    ("not an image", "corrupt frame: empty image"),
])
def test_corrupt_or_empty_frames(image, words):
    res = solver().solve(Frame(0.0, image))
    assert res.fix is None and res.reason.startswith(words), res.reason


def test_random_garbage_frame_gives_no_wrong_fix():
    rng = np.random.default_rng(5)
    for _ in range(5):
        img = rng.integers(0, 256, (480, 640), dtype=np.uint8)
        res = solver().solve(Frame(0.0, img))
        assert res.fix is None


def test_bad_reprojection_gives_no_fix():
    f = render_eta(POSES[2])
    res = solver(max_reproj_px=0.01).solve(f)
    assert res.fix is None and res.reason.startswith("bad reprojection: RMS")


def test_wrong_distortion_is_caught_by_the_reprojection_check():
    f = render_eta(POSES[2])
    wrong = dataclasses.replace(camera(), dist=np.array([-0.45, 0.25, 0.0, 0.0, 0.0]))
    res = MarkerPoseSolver(wrong, small_map()).solve(f)
    assert res.fix is None and res.reason.startswith(("bad reprojection", "too few consistent markers",
                                                      "poorly determined pose", "inconsistent markers")), res.reason


def test_impossible_jump_then_reacquisition():
    s = solver(max_speed_mps=1.0, jump_margin_m=0.1, reacquire_frames=3)
    a = render_eta(POSES[0])
    assert s.solve(a).fix is not None
    # 0.1 s later the vehicle "is" 1.2 m away: impossible at 1 m/s
    far = np.array(POSES[0]) + np.array([1.2, 0.0, 0.0, 0, 0, 0])
    reasons = []
    for k in range(1, 4):
        f = render_eta(far, seed=k)
        f.t = 0.1 * k
        r = s.solve(f)
        reasons.append(r.reason)
        if k < 3:
            assert r.fix is None and r.reason.startswith("impossible jump: 1.2"), r.reason
    # three consistent fixes in a row re-seat the track (a wrong first fix cannot lock it out)
    assert reasons[2] is None
    f = render_eta(far, seed=9)
    f.t = 0.4
    assert s.solve(f).fix is not None


def test_slow_motion_passes_the_gate():
    s = solver(max_speed_mps=1.0, jump_margin_m=0.05)
    for k in range(5):
        eta = np.array(POSES[0]) + np.array([0.05 * k, 0.0, 0.0, 0, 0, 0])
        f = render_eta(eta, seed=k)
        f.t = 0.1 * k
        assert s.solve(f).fix is not None


def test_params_from_options_validate():
    from liva_fsw.core.config import ConfigError
    assert MapperParams.from_options({"min_markers": 1, "refine": "vvs"}).refine == "vvs"
    with pytest.raises(ConfigError, match=r"position.refine = 'gauss': one of lm, vvs"):
        MapperParams.from_options({"refine": "gauss"})
    with pytest.raises(ConfigError, match=r"position.max_reproj_px = -1"):
        MapperParams.from_options({"max_reproj_px": -1})


def test_vvs_refinement_is_as_accurate():
    f = render_eta(POSES[3], seed=3)
    res = solver(refine="vvs").solve(f)
    assert res.fix is not None and np.linalg.norm(res.fix.xyz - f.truth[:3]) < 0.02
