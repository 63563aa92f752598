"""Marker pose solver: one camera frame -> the vehicle's pose in the pool frame, or the reason
there is none (paper §2.4: "a mapping algorithm which uses the onboard camera data to calculate
position data of the vehicle with respect to the predefined pool map").  Per frame:

1. ``cv2.aruco.ArucoDetector`` (OpenCV 5) finds the markers, with sub-pixel corner refinement;
2. their ids are matched to the map (ids not in the map are reported and ignored);
3. ONE pose is solved from all visible corners together: ``cv2.solvePnPRansac`` rejects outliers
   (a mis-read id, a marker that was moved), ``cv2.solvePnPRefineLM`` (or ``...VVS``) refines on
   the inliers; a single marker (when allowed) goes through ``SOLVEPNP_IPPE_SQUARE`` with its
   two-fold ambiguity checked;
4. camera pose -> body pose through the camera mounting (extrinsics, :func:`body_from_camera`), and
   a 3x3 position covariance from the PnP Jacobian scaled by the measured reprojection error.

No fix is better than a wrong fix: too few markers, a bad reprojection error, a pose outside the
pool or a jump faster than the vehicle can move (the jump gate) all give "no fix" with the reason.

Pure computation on one thread (frame in, :class:`SolveResult` out); the ``PositionSource`` driver
that runs it on a frame source is :mod:`liva_fsw.drivers.pose_mapper`, the floor-mosaic variant
:mod:`liva_fsw.drivers.feature_map`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from liva_fsw.core.config import Section
from liva_fsw.core.ports import PositionFix
from liva_fsw.core.rotations import euler_from_R
from liva_fsw.drivers.camera_model import CameraModel
from liva_fsw.drivers.frames import Frame
from liva_fsw.drivers.pool_map import PoolMap


@dataclass(frozen=True)
class MapperParams:
    min_markers: int = 2              # markers (inliers) a fix needs; 1 allows single-marker IPPE fixes
    max_reproj_px: float = 1.0        # RMS reprojection error above which there is no fix
    max_sigma_m: float = 0.03         # a fix whose position 1-sigma (largest axis) exceeds this is refused
    ransac_px: float = 3.0            # RANSAC inlier threshold
    ransac_iterations: int = 100
    refine: str = "lm"                # "lm" (solvePnPRefineLM) or "vvs" (solvePnPRefineVVS)
    corner_refinement: str = "subpix"  # subpix | contour | apriltag | none
    max_speed_mps: float = 2.0        # faster than this between fixes is "an impossible jump"
    jump_margin_m: float = 0.15       # plus this much
    reacquire_frames: int = 10        # consistent rejected fixes in a row that re-seat the track (at least;
                                      # more while the old track had more support: see _gate)
    pool_margin_m: float = 0.5        # a camera further than this outside the pool box is rejected
    ambiguity_ratio: float = 4.0      # single marker: 2nd IPPE solution's error / best's must exceed this
    sigma_floor_px: float = 0.15      # lower bound of the corner noise used for the covariance
    # the detector's own systematic corner error (OpenCV's ArUco sub-pixel corners sit 0.15-0.2 px
    # off on blurred, low-contrast edges): a bias the fit absorbs, invisible in the residual (a
    # single marker leaves 2 degrees of freedom), so it is added to the noise, never averaged away
    corner_bias_px: float = 0.2

    @classmethod
    def from_options(cls, options: dict, file=None, *, section: Section | None = None) -> "MapperParams":
        """The fields given in ``options``, validated; ``section``: ``options`` as the camera
        driver's Section (errors name ``drivers.position.options.<key>``; default ``position.<key>``)."""
        s = section or Section(options, file, "position.")
        kw = {}
        for key, kind in (("min_markers", "int"), ("ransac_iterations", "int"), ("reacquire_frames", "int")):
            if s.has(key):
                kw[key] = s.integer(key, lo=1, hi=10000)
        for key, hi in (("max_reproj_px", 50.0), ("max_sigma_m", 10.0), ("ransac_px", 50.0), ("max_speed_mps", 20.0),
                        ("jump_margin_m", 10.0), ("pool_margin_m", 10.0), ("sigma_floor_px", 10.0)):
            if s.has(key):
                kw[key] = s.number(key, lo=0.0, lo_open=True, hi=hi)
        if s.has("corner_bias_px"):
            kw["corner_bias_px"] = s.number("corner_bias_px", lo=0.0, hi=10.0)
        if s.has("ambiguity_ratio"):
            kw["ambiguity_ratio"] = s.number("ambiguity_ratio", lo=1.0, hi=1e6)
        if s.has("refine"):
            kw["refine"] = s.string("refine", choices=["lm", "vvs"])
        if s.has("corner_refinement"):
            kw["corner_refinement"] = s.string("corner_refinement", choices=["subpix", "contour", "apriltag", "none"])
        return cls(**kw)


@dataclass
class SolveResult:
    fix: PositionFix | None
    reason: str | None                 # why there is no fix (None when there is one)
    detail: dict


def body_from_camera(rvec, tvec, camera: CameraModel):
    """PnP pose (pool -> camera) to body pose in the pool frame: (R_pb, p_b)."""
    import cv2
    R_cp, _ = cv2.Rodrigues(rvec)
    R_pc = R_cp.T
    p_c = -R_pc @ tvec.reshape(3)
    R_pb = R_pc @ camera.mount_R.T
    p_b = p_c - R_pb @ camera.mount_position
    return R_pb, p_b, p_c


class MarkerPoseSolver:
    """Frame -> body pose in the pool frame (or the reason there is none).  Not thread-safe;
    one per worker."""

    def __init__(self, camera: CameraModel, pool_map: PoolMap, params: MapperParams | None = None):
        self._init_common(camera, pool_map, params)
        cv2 = self.cv2
        dp = cv2.aruco.DetectorParameters()
        dp.cornerRefinementMethod = {"subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
                                     "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
                                     "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
                                     "none": cv2.aruco.CORNER_REFINE_NONE}[self.p.corner_refinement]
        dp.cornerRefinementWinSize = 4
        dp.cornerRefinementMaxIterations = 30
        dp.cornerRefinementMinAccuracy = 0.01
        # Two threshold scales (7 and 17 px) instead of three: enough for markers of 30-250 px.
        dp.adaptiveThreshWinSizeMin = 7
        dp.adaptiveThreshWinSizeMax = 17
        dp.adaptiveThreshWinSizeStep = 10
        dp.minMarkerPerimeterRate = 0.05
        self.detector = cv2.aruco.ArucoDetector(pool_map.aruco_dictionary(), dp)

    def _init_common(self, camera: CameraModel, pool_map, params: MapperParams | None) -> None:
        import cv2
        self.cv2 = cv2
        self.camera = camera
        self.map = pool_map
        self.p = params or MapperParams()
        self.K = camera.K.astype(np.float64)
        self.dist = camera.dist.astype(np.float64)
        # jump gate state: the last accepted fix, how many fixes in a row the track has, and the
        # run of rejected but mutually consistent fixes (a candidate track)
        self._last: tuple[float, np.ndarray] | None = None
        self._track_len = 0
        self._cand: list[tuple[float, np.ndarray]] = []

    def reset_track(self) -> None:
        self._last = None
        self._track_len = 0
        self._cand = []

    # -- per frame ---------------------------------------------------------------------------
    def solve(self, frame: Frame) -> SolveResult:
        t_start = time.perf_counter()
        res = self._solve(frame)
        res.detail["processing_s"] = time.perf_counter() - t_start
        if res.fix is not None:
            res.fix.quality["processing_s"] = res.detail["processing_s"]
        return res

    def _check_image(self, img) -> tuple[np.ndarray | None, str | None]:
        cv2 = self.cv2
        if img is None:
            return None, "corrupt frame: the camera delivered no image"
        if not isinstance(img, np.ndarray) or img.size == 0:
            return None, "corrupt frame: empty image"
        if img.dtype != np.uint8:
            return None, f"corrupt frame: pixel type {img.dtype} (need 8-bit)"
        if img.ndim == 3 and img.shape[2] in (3, 4):
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        elif img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        if img.ndim != 2:
            return None, f"corrupt frame: image shape {img.shape}"
        h, w = img.shape
        if (w, h) != (self.camera.width, self.camera.height):
            return None, (f"frame size {w}x{h} does not match the camera file "
                          f"({self.camera.width}x{self.camera.height}, {self.camera.source})")
        if int(img.max()) - int(img.min()) < 8:
            return None, "nothing visible: the frame has no contrast"
        return img, None

    def _solve(self, frame: Frame) -> SolveResult:
        cv2 = self.cv2
        p = self.p
        detail: dict = {"frame": frame.index}
        grey, why = self._check_image(frame.image)
        if grey is None:
            return SolveResult(None, why, detail)
        corners, ids, _rej = self.detector.detectMarkers(grey)
        if ids is None or len(ids) == 0:
            return SolveResult(None, "no markers detected", detail)
        ids = ids.reshape(-1).astype(int)
        known = np.array([int(i) in self.map.markers for i in ids], bool)
        unknown = sorted(int(i) for i in ids[~known])
        detail.update(markers_seen=int(len(ids)), unknown_ids=unknown)
        if not known.any():
            return SolveResult(None, f"markers not in the map (ids {unknown})", detail)
        kid = ids[known]
        img_pts = np.concatenate([corners[i].reshape(4, 2) for i in np.flatnonzero(known)]).astype(np.float64)
        obj_pts = np.concatenate([self.map.markers[int(i)].corners() for i in kid]).astype(np.float64)
        n_known = int(len(kid))
        if n_known < p.min_markers:
            return SolveResult(None, f"too few markers: {n_known} in the map, need {p.min_markers}", detail)
        if n_known == 1:
            sol = self._single_marker(int(kid[0]), img_pts)
            if isinstance(sol, str):
                return SolveResult(None, sol, detail)
            rvec, tvec = sol
            inl_mask = np.ones(4, bool)
        else:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                obj_pts, img_pts, self.K, self.dist, iterationsCount=p.ransac_iterations,
                reprojectionError=p.ransac_px, confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
            if not ok or inliers is None:
                return SolveResult(None, "PnP failed: no consistent pose from the markers", detail)
            inl_mask = np.zeros(len(obj_pts), bool)
            inl_mask[inliers.reshape(-1)] = True
            # a marker counts if at least 3 of its corners are inliers; its outlier corners go
            per_marker = inl_mask.reshape(-1, 4).sum(1)
            good = per_marker >= 3
            detail["outlier_ids"] = sorted(int(i) for i in kid[~good])
            if good.sum() < p.min_markers:
                return SolveResult(None, f"too few consistent markers: {int(good.sum())} of {n_known} agree "
                                         f"on one pose, need {p.min_markers}", detail)
            n_bad = int((~good).sum())
            if n_bad >= int(good.sum()):
                # as many markers disagree as agree: RANSAC picked one of two stories, and the
                # other may be the true one (two misplaced markers against two right ones)
                return SolveResult(None, f"inconsistent markers: {n_bad} of {n_known} disagree with the pose "
                                         f"the other {int(good.sum())} give (ids {detail['outlier_ids'][:8]}"
                                         f"{' ...' if n_bad > 8 else ''}); "
                                         "no majority, no fix", detail)
            inl_mask &= np.repeat(good, 4)
            if inl_mask.sum() < 6:
                return SolveResult(None, "too few inlier corners for a pose", detail)
        markers_used = int(inl_mask.sum() // 4) if n_known > 1 else 1
        extra = {"markers_used": markers_used, "markers_seen": int(len(ids)), "unknown_ids": unknown,
                 "outlier_ids": detail.get("outlier_ids", [])}
        return self._finish(frame, obj_pts[inl_mask], img_pts[inl_mask], rvec, tvec, detail, extra)

    def _finish(self, frame: Frame, O: np.ndarray, I: np.ndarray, rvec, tvec, detail: dict,
                extra: dict) -> SolveResult:
        """Refine on the inliers, check reprojection, plausibility, certainty and the jump gate,
        and build the fix (shared by the marker and the feature-map solvers)."""
        cv2 = self.cv2
        p = self.p
        if p.refine == "vvs":
            rvec, tvec = cv2.solvePnPRefineVVS(O, I, self.K, self.dist, rvec, tvec)
        else:
            rvec, tvec = cv2.solvePnPRefineLM(O, I, self.K, self.dist, rvec, tvec)
        proj, jac = cv2.projectPoints(O, rvec, tvec, self.K, self.dist)
        resid = (proj.reshape(-1, 2) - I)
        err = np.sqrt((resid ** 2).sum(1))
        rms = float(np.sqrt(np.mean(err ** 2)))
        detail.update(extra, reproj_rms_px=rms, reproj_max_px=float(err.max()))
        if not math.isfinite(rms) or rms > p.max_reproj_px:
            return SolveResult(None, f"bad reprojection: RMS {rms:.2f} px > {p.max_reproj_px:g} px", detail)
        R_pb, p_b, p_c = body_from_camera(rvec, tvec, self.camera)
        rng_m = float(np.mean(np.linalg.norm(O - p_c, axis=1)))      # mean range to the points used
        pb = self.map.pool
        m = p.pool_margin_m
        inside = (pb.x_range[0] - m <= p_c[0] <= pb.x_range[1] + m and pb.y_range[0] - m <= p_c[1] <= pb.y_range[1] + m
                  and pb.surface_z - m <= p_c[2] <= pb.floor_z + m)
        if not inside or not np.all(np.isfinite(p_b)):
            return SolveResult(None, f"impossible pose: camera at {np.round(p_c, 2).tolist()} is outside the pool", detail)
        cov = self._covariance(O, rvec, tvec, jac, rms)
        sig = float(np.sqrt(np.max(np.diag(cov))))
        if not math.isfinite(sig) or sig > p.max_sigma_m:
            return SolveResult(None, f"poorly determined pose: position 1-sigma {sig * 100:.1f} cm > "
                                     f"{p.max_sigma_m * 100:g} cm", detail)
        gate = self._gate(frame.t, p_b)
        if gate is not None:
            detail["jump_m"] = gate[1]
            return SolveResult(None, gate[0], detail)
        quality = dict(extra)
        quality.update({"corners": int(len(O)), "reproj_rms_px": rms, "reproj_max_px": float(err.max()),
                        "range_m": rng_m, "sigma_xyz_m": np.sqrt(np.diag(cov)).tolist(), "frame": frame.index})
        fix = PositionFix(t=frame.t, xyz=p_b, euler=euler_from_R(R_pb), covariance=cov, quality=quality)
        return SolveResult(fix, None, detail)

    def _single_marker(self, mid: int, img_pts: np.ndarray):
        """One marker: IPPE_SQUARE gives two poses; accept only if the best is clearly better."""
        cv2 = self.cv2
        mk = self.map.markers[mid]
        h = mk.side / 2
        local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(local, img_pts, self.K, self.dist,
                                                    flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if n < 1:
            return "PnP failed on the single marker"
        errs = np.asarray(errs).reshape(-1)
        if n >= 2 and errs[1] < self.p.ambiguity_ratio * max(errs[0], 1e-3):
            return (f"ambiguous single-marker pose (marker {mid}: the two solutions reproject to "
                    f"{errs[0]:.2f} and {errs[1]:.2f} px)")
        R_cm, _ = cv2.Rodrigues(rvecs[0])
        # marker frame -> pool: X_p = R_pm X_m + c  =>  X_c = R_cm R_pm^T (X_p - c) + t
        R_cp = R_cm @ mk.R.T
        t = tvecs[0].reshape(3) - R_cp @ mk.position
        rvec, _ = cv2.Rodrigues(R_cp)
        return rvec, t.reshape(3, 1)

    def _gate(self, t: float, xyz: np.ndarray):
        """Impossible-jump gate with re-acquisition: (reason, jump) or None when the fix is accepted.

        A fix is possible if it is within ``jump_margin_m + max_speed_mps * dt`` of the last
        accepted one.  Once one is rejected, ``dt`` stops growing for the fixes that follow it:
        they are judged at the time of the step (the first rejected fix), so a sustained offset --
        a step the vehicle cannot make -- stays rejected however long it lasts, instead of
        passing once enough time has gone by.  A run of rejected fixes that agree with each other
        re-seats the track (so a wrong first fix cannot lock the mapper out) after
        ``reacquire_frames`` fixes, or as many as the old track had in a row (at most three times
        that), whichever is more.  After a gap with no fix at all, dt covers the gap."""
        p = self.p
        if self._last is None:
            self._last = (t, xyz)
            self._track_len = 1
            return None
        t0, x0 = self._last
        t_step = self._cand[0][0] if self._cand else t
        dt = abs(t_step - t0)
        jump = float(np.linalg.norm(xyz - x0))
        if jump <= p.jump_margin_m + p.max_speed_mps * dt:
            self._last = (t, xyz)
            self._track_len += 1
            self._cand = []
            return None
        # rejected; keep the run of candidates that agree with each other
        if self._cand:
            tc, xc = self._cand[-1]
            if np.linalg.norm(xyz - xc) > p.jump_margin_m + p.max_speed_mps * abs(t - tc):
                self._cand = []
        self._cand.append((t, xyz))
        need = max(p.reacquire_frames, min(self._track_len, 3 * p.reacquire_frames))
        if len(self._cand) >= need:
            self._last = (t, xyz)
            self._track_len = len(self._cand)
            self._cand = []
            return None
        return (f"impossible jump: {jump:.2f} m in {dt:.2f} s from the last fix "
                f"(limit {p.jump_margin_m:g} m + {p.max_speed_mps:g} m/s; {len(self._cand)} of {need} "
                f"consistent fixes to re-seat the track)", jump)

    def _covariance(self, O, rvec, tvec, jac, rms) -> np.ndarray:
        """Position covariance: sigma^2 (J^T J)^-1 of the 6 pose parameters, mapped to the body
        origin by a numerical Jacobian of the camera->body transform."""
        J = jac[:, :6]
        noise = max(rms * math.sqrt(len(O) * 2 / max(len(O) * 2 - 6, 1)), self.p.sigma_floor_px)
        sigma = math.hypot(noise, self.p.corner_bias_px)     # the detector's bias does not show in rms
        try:
            C6 = sigma ** 2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            return np.eye(3)
        x0 = np.concatenate([rvec.reshape(3), tvec.reshape(3)])

        def f(x):
            return body_from_camera(x[:3].reshape(3, 1), x[3:].reshape(3, 1), self.camera)[1]

        base = f(x0)
        G = np.empty((3, 6))
        for k in range(6):
            dx = np.zeros(6)
            dx[k] = 1e-6
            G[:, k] = (f(x0 + dx) - base) / 1e-6
        C = G @ C6 @ G.T
        return 0.5 * (C + C.T)
