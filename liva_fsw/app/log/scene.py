"""Foxglove well-known messages of the operator's view: the pool and its markers, the vehicle's
frames, the reference and flown paths, the camera image with what the pose mapper saw.

Frames (the 3-D panel's tree)::

    pool          display frame: x north, y west, z up (Foxglove's 3-D panel has z up)
     └ pool_ned   the pool frame of the whole project (NED, z down): rotated pi about x
        ├ liva        the vehicle as estimated (eta_hat; body frame x forward, y right, z down)
        │  └ camera   the camera's optical frame (x right, y down, z out of the lens), from the
        │             camera file's mounting
        └ liva_true   the true vehicle (simulated backend only)

Everything here only builds messages (``foxglove.messages``); the recorder encodes and logs them.
"""
from __future__ import annotations

import math

import numpy as np
from foxglove.messages import (
    CameraCalibration,
    Color,
    CubePrimitive,
    FrameTransform,
    FrameTransforms,
    ImageAnnotations,
    LinePrimitive,
    LinePrimitiveLineType,
    Point2,
    Point3,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextAnnotation,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from liva_fsw.core.rotations import quat_from_euler

FRAME_DISPLAY = "pool"
FRAME_POOL = "pool_ned"
FRAME_BODY = "liva"
FRAME_TRUE = "liva_true"
FRAME_CAMERA = "camera"

WHITE = Color(r=1, g=1, b=1, a=1)
BLACK = Color(r=0, g=0, b=0, a=1)
WATER = Color(r=0.2, g=0.5, b=0.9, a=0.08)
EDGE = Color(r=0.3, g=0.6, b=1.0, a=0.9)
FLOOR = Color(r=0.75, g=0.8, b=0.85, a=0.6)
REF = Color(r=0.1, g=0.1, b=0.1, a=0.9)
FLOWN = Color(r=0.95, g=0.45, b=0.05, a=1.0)
TRUE = Color(r=0.1, g=0.7, b=0.2, a=1.0)
GREEN = Color(r=0.1, g=0.9, b=0.2, a=1.0)
RED = Color(r=1.0, g=0.15, b=0.1, a=1.0)
ORANGE = Color(r=1.0, g=0.6, b=0.0, a=1.0)
BLUE = Color(r=0.2, g=0.6, b=1.0, a=1.0)
SHADE = Color(r=0, g=0, b=0, a=0.6)


def stamp(t: float) -> Timestamp:
    t = max(0.0, float(t))
    sec = int(t)
    return Timestamp(sec, min(999_999_999, int(round((t - sec) * 1e9))))


def _quat_wxyz(q) -> Quaternion:
    w, x, y, z = (float(v) for v in q)
    return Quaternion(x=x, y=y, z=z, w=w)


def quat_from_R(R: np.ndarray) -> Quaternion:
    """Rotation matrix -> Foxglove quaternion (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def pose(xyz, q: Quaternion | None = None) -> Pose:
    return Pose(position=Vector3(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
                orientation=q or Quaternion(x=0, y=0, z=0, w=1))


# ---- transforms ----------------------------------------------------------------------------------

_POOL_IN_DISPLAY = Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)      # pi about x: NED -> north-west-up


def body_transform(t: float, eta: np.ndarray, child: str) -> FrameTransform:
    return FrameTransform(timestamp=stamp(t), parent_frame_id=FRAME_POOL, child_frame_id=child,
                          translation=Vector3(x=float(eta[0]), y=float(eta[1]), z=float(eta[2])),
                          rotation=_quat_wxyz(quat_from_euler(eta[3:6])))


def static_transforms(t: float, camera=None) -> list[FrameTransform]:
    out = [FrameTransform(timestamp=stamp(t), parent_frame_id=FRAME_DISPLAY, child_frame_id=FRAME_POOL,
                          translation=Vector3(x=0, y=0, z=0), rotation=_POOL_IN_DISPLAY)]
    if camera is not None:
        out.append(FrameTransform(timestamp=stamp(t), parent_frame_id=FRAME_BODY, child_frame_id=FRAME_CAMERA,
                                  translation=Vector3(x=float(camera.mount_position[0]),
                                                      y=float(camera.mount_position[1]),
                                                      z=float(camera.mount_position[2])),
                                  rotation=quat_from_R(camera.mount_R)))
    return out


def transforms(t: float, eta_hat: np.ndarray | None, eta_true: np.ndarray | None, static=()) -> FrameTransforms:
    tfs = list(static)
    if eta_hat is not None and np.all(np.isfinite(eta_hat)):
        tfs.append(body_transform(t, eta_hat, FRAME_BODY))
    if eta_true is not None and np.all(np.isfinite(eta_true)):
        tfs.append(body_transform(t, eta_true, FRAME_TRUE))
    return FrameTransforms(transforms=tfs)


# ---- the pool ------------------------------------------------------------------------------------

def _box_edges(x0, x1, y0, y1, z0, z1) -> list[Point3]:
    c = [(x, y, z) for z in (z0, z1) for y in (y0, y1) for x in (x0, x1)]
    pairs = [(0, 1), (2, 3), (0, 2), (1, 3), (4, 5), (6, 7), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
    return [Point3(x=c[i][0], y=c[i][1], z=c[i][2]) for p in pairs for i in p]


def pool_scene(t: float, pool_map) -> SceneUpdate:
    """The pool box (water, floor, edges) and every marker of the map (a black square with its id),
    in the pool frame."""
    pb = pool_map.pool
    (x0, x1), (y0, y1), zs, zf = pb.x_range, pb.y_range, pb.surface_z, pb.floor_z
    centre = ((x0 + x1) / 2, (y0 + y1) / 2, (zs + zf) / 2)
    box = SceneEntity(
        timestamp=stamp(t), frame_id=FRAME_POOL, id="pool",
        cubes=[CubePrimitive(pose=pose(centre), size=Vector3(x=x1 - x0, y=y1 - y0, z=zf - zs), color=WATER),
               CubePrimitive(pose=pose(((x0 + x1) / 2, (y0 + y1) / 2, zf + 0.01)),
                             size=Vector3(x=x1 - x0, y=y1 - y0, z=0.02), color=FLOOR)],
        lines=[LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=2.0, scale_invariant=True,
                             points=_box_edges(x0, x1, y0, y1, zs, zf), color=EDGE)])
    cubes, texts = [], []
    for mid, m in sorted(getattr(pool_map, "markers", {}).items()):
        q = quat_from_R(m.R)
        lift = m.position + m.R[:, 2] * 0.004          # just in front of the face it is laid on
        cubes.append(CubePrimitive(pose=pose(m.position, q), size=Vector3(x=m.side * 1.25, y=m.side * 1.25, z=0.004),
                                   color=WHITE))
        cubes.append(CubePrimitive(pose=pose(lift, q), size=Vector3(x=m.side, y=m.side, z=0.004), color=BLACK))
        texts.append(TextPrimitive(pose=pose(m.position + m.R[:, 2] * 0.08), billboard=True, font_size=14.0,
                                   scale_invariant=True, color=ORANGE, text=str(mid)))
    markers = [SceneEntity(timestamp=stamp(t), frame_id=FRAME_POOL, id="markers", cubes=cubes, texts=texts)] if cubes else []
    return SceneUpdate(entities=[box] + markers)


# ---- paths ---------------------------------------------------------------------------------------

def path_entity(t: float, ident: str, xyz: np.ndarray, color: Color, thickness: float = 3.0) -> SceneEntity:
    pts = [Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in xyz if np.all(np.isfinite(p[:3]))]
    return SceneEntity(timestamp=stamp(t), frame_id=FRAME_POOL, id=ident,
                       lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=thickness,
                                            scale_invariant=True, points=pts, color=color)])


def reference_path(t: float, ref_obj, duration_s: float, *, max_points: int = 4000) -> SceneUpdate:
    """The mission's whole reference path (sampled over its duration), in the pool frame."""
    n = int(min(max_points, max(2, duration_s * 10 + 1)))
    ts = np.linspace(0.0, duration_s, n)
    xyz = np.array([np.asarray(ref_obj.eval(float(s)))[0, :3] for s in ts])
    return SceneUpdate(entities=[path_entity(t, "reference", xyz, REF, 2.0)])


# ---- the camera ----------------------------------------------------------------------------------

def calibration(t: float, camera) -> CameraCalibration:
    K = np.asarray(camera.K, float)
    D = [float(v) for v in np.asarray(camera.dist, float).reshape(-1)]
    P = [K[0, 0], K[0, 1], K[0, 2], 0.0, K[1, 0], K[1, 1], K[1, 2], 0.0, 0.0, 0.0, 1.0, 0.0]
    return CameraCalibration(timestamp=stamp(t), frame_id=FRAME_CAMERA, width=int(camera.width),
                             height=int(camera.height), distortion_model="plumb_bob" if len(D) <= 5 else "rational_polynomial",
                             D=(D + [0.0] * 5)[:max(5, len(D))], K=[float(v) for v in K.reshape(-1)],
                             R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=[float(v) for v in P])


def _quad(t, pts, color, thickness=2.0) -> PointsAnnotation:
    return PointsAnnotation(timestamp=stamp(t), type=PointsAnnotationType.LineLoop,
                            points=[Point2(x=float(p[0]), y=float(p[1])) for p in pts],
                            outline_color=color, thickness=thickness)


def fix_text(res) -> tuple[str, Color]:
    """One line about the fix (or why there is none) of a pose-mapper result."""
    if res is None:
        return "no pose-mapper result", ORANGE
    if res.fix is not None:
        q = res.fix.quality
        sig = q.get("sigma_xyz_m") or [float("nan")] * 3
        return (f"FIX  markers {q.get('markers_used', '?')}/{q.get('markers_seen', '?')}  "
                f"reproj {q.get('reproj_rms_px', float('nan')):.2f} px  "
                f"sigma {100 * max(sig):.1f} cm  range {q.get('range_m', float('nan')):.1f} m"), GREEN
    return f"NO FIX: {res.reason}", RED


def annotations(t: float, scale: float, detected, res, projected=None) -> ImageAnnotations:
    """What the pose mapper saw in a frame: detected markers (green: used in the fix, red: outliers,
    orange: not in the map), the map's markers that the fix puts wholly in the frame but were not
    detected (blue), and the fix quality.
    ``detected``: (corners list, ids) from the ArUco detector; ``projected``: {id: (4, 2) px}."""
    pts, texts = [], []
    detail = res.detail if res is not None else {}
    outliers = set(detail.get("outlier_ids", []))
    unknown = set(detail.get("unknown_ids", []))
    corners, ids = detected if detected is not None else ([], None)
    seen = set() if ids is None else {int(i) for i in np.asarray(ids).reshape(-1)}
    if projected:                       # in the frame at the fix, but not detected
        for mid, quad in projected.items():
            if mid not in seen:
                pts.append(_quad(t, np.asarray(quad) * scale, BLUE, 1.0))
    if ids is not None:
        for c, i in zip(corners, np.asarray(ids).reshape(-1)):
            i = int(i)
            color = ORANGE if i in unknown else RED if i in outliers else GREEN
            q = np.asarray(c, float).reshape(4, 2) * scale
            pts.append(_quad(t, q, color, 2.0))
            texts.append(TextAnnotation(timestamp=stamp(t), position=Point2(x=float(q[0, 0]), y=float(q[0, 1]) - 4),
                                        text=str(i), font_size=12.0, text_color=color, background_color=SHADE))
    line, color = fix_text(res)
    texts.append(TextAnnotation(timestamp=stamp(t), position=Point2(x=6.0, y=18.0), text=line, font_size=14.0,
                                text_color=color, background_color=SHADE))
    return ImageAnnotations(points=pts, texts=texts)
