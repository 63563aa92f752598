"""Pose mapper hardening (issue 11, "Pose mapper"), on rendered frames of the simulated pool.

* ties: four markers in view, two of them misplaced in the map by the same 0.35 m (a consistent
  wrong pair): no fix ("inconsistent markers"), every frame.  The old solver let RANSAC pick a
  side and gave wrong fixes ~35 cm off (here 2 of 20 frames; 19 of 73 in the issue).  With one
  misplaced marker of four the majority still gives the right fix.
* the jump gate: a sustained 0.35 m offset after a long track stays rejected (the old gate let
  the allowed jump grow with the time since the last fix and accepted it after one frame); a
  wrong first fix is still re-seated; after a real gap a move passes at once.
* single-marker sigma: with the detector's 0.2 px corner bias (corners pulled toward the marker
  centre, as OpenCV's sub-pixel refinement does on soft edges) the reported sigma covers the
  error: 95 % of the fixes within 2.6 sigma (old: 3.5 sigma, as the 0.15 px floor ignored the bias).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from liva_fsw.drivers.pose_solver import MapperParams, MarkerPoseSolver
from test_camera_common import camera, render_eta, small_map

VIEW = np.array([0.25, 0.0, -0.2, 0.0, 0.0, 0.0])      # markers 28, 29, 36, 37 in view


def moved_map(ids, dx=0.35):
    m = small_map()
    markers = dict(m.markers)
    for i in ids:
        markers[i] = dataclasses.replace(m.markers[i], position=m.markers[i].position + np.array([dx, 0.0, 0.0]))
    return dataclasses.replace(m, markers=markers)


def near_view(k, rng):
    return VIEW + np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05),
                            0.0, 0.0, rng.uniform(-0.05, 0.05)])


def test_two_right_two_misplaced_is_no_fix():
    bad = moved_map((29, 37))
    rng = np.random.default_rng(0)
    for k in range(20):
        eta = near_view(k, rng)
        r = MarkerPoseSolver(camera(), bad).solve(render_eta(eta, seed=k))
        assert r.fix is None and r.reason.startswith("inconsistent markers: 2 of 4 disagree"), (k, r.reason)


def test_one_misplaced_of_four_is_outvoted():
    bad = moved_map((29,))
    rng = np.random.default_rng(1)
    for k in range(5):
        eta = near_view(k, rng)
        r = MarkerPoseSolver(camera(), bad).solve(render_eta(eta, seed=k))
        assert r.fix is not None, r.reason
        assert r.fix.quality["outlier_ids"] == [29]
        assert np.linalg.norm(r.fix.xyz - eta[:3]) < 0.02


def gate_solver(**kw):
    return MarkerPoseSolver(camera(), small_map(), MapperParams(**kw))


def test_jump_gate_rejects_a_sustained_offset():
    s = gate_solver()                       # defaults: 2 m/s, 0.15 m margin, re-seat after >= 10
    dt = 1 / 15
    x0 = np.array([0.2, 0.1, -0.5])
    t = 0.0
    for _ in range(30):                      # a settled track at 15 fps
        assert s._gate(t, x0) is None
        t += dt
    offset = x0 + np.array([0.35, 0.0, 0.0])
    for k in range(25):                      # 0.35 m away from one frame to the next, and it stays there
        g = s._gate(t, offset)
        assert g is not None and g[0].startswith("impossible jump: 0.35"), (k, g)
        t += dt
    # the old track comes back: accepted (the gate never moved)
    assert s._gate(t, x0) is None


def test_jump_gate_reseats_a_wrong_first_fix():
    s = gate_solver()
    dt = 1 / 15
    assert s._gate(0.0, np.array([3.0, 3.0, 0.0])) is None      # a wrong first fix
    right = np.array([0.0, 0.0, -0.5])
    results = [s._gate(dt * (k + 1), right) for k in range(12)]
    assert all(r is not None for r in results[:9]) and results[9] is None   # re-seated at the 10th
    assert s._gate(dt * 14, right) is None


def test_jump_gate_after_a_gap():
    s = gate_solver()
    x0 = np.array([0.0, 0.0, -0.5])
    for k in range(30):
        s._gate(k / 15, x0)
    # no fix for 2 s (the camera lost the floor), the vehicle moved 1 m meanwhile: possible
    assert s._gate(30 / 15 + 2.0, x0 + np.array([1.0, 0.0, 0.0])) is None


class _BiasedDetector:
    """The real detector, then every corner pulled 0.2 px toward its marker's centre."""

    def __init__(self, det, bias_px):
        self.det, self.b = det, bias_px

    def detectMarkers(self, img):
        corners, ids, rej = self.det.detectMarkers(img)
        out = []
        for c in corners:
            c4 = c.reshape(4, 2).astype(np.float64)
            d = c4 - c4.mean(0)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            out.append((c4 - self.b * d).reshape(c.shape).astype(np.float32))
        return tuple(out), ids, rej


def test_single_marker_sigma_covers_the_detector_bias():
    m = small_map()
    only = dataclasses.replace(m, markers={27: m.markers[27]})
    c = m.markers[27].position
    rng = np.random.default_rng(1)
    z = []
    for k in range(100):
        eta = np.array([c[0] + rng.uniform(-0.3, 0.3), c[1] + rng.uniform(-0.3, 0.3), rng.uniform(-1.5, 0.4),
                        rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-3, 3)])
        s = MarkerPoseSolver(camera(), only, MapperParams(min_markers=1, max_sigma_m=10.0, max_reproj_px=5.0))
        s.detector = _BiasedDetector(s.detector, 0.2)
        r = s.solve(render_eta(eta, seed=k))
        if r.fix is None:
            continue
        sig = np.sqrt(np.diag(r.fix.covariance))
        z.append(float(np.max(np.abs(r.fix.xyz - eta[:3]) / sig)))
    assert len(z) >= 40
    assert np.percentile(z, 95) < 2.6, np.percentile(z, 95)
