"""Simulated pool camera: renders what the camera sees of the pool map from a true vehicle pose.

The renderer is a ray caster: every pixel's ray (through the calibrated intrinsics *and*
distortion, from ``cv2.undistortPointsIter`` once per camera) is intersected with textured planes
-- the pool floor and the four walls with their markers, or any other plane (a ChArUco board for the
calibration tests, a floor mosaic for the feature map).  Textures are sampled with ``cv2.remap`` from
a mip-map level chosen by the pixel footprint, and markers are rasterised into the textures with
4x4 super-sampling, so edges are anti-aliased and corner positions unbiased.

Water and sensor effects (all in :class:`SimCameraConfig`): attenuation and back-scatter with range,
uneven light (vignetting and moving caustics), optical blur, motion blur from the true velocity
during the exposure, read + shot noise, and "blackout" frames where nothing can be seen (turbidity,
bubbles).  :class:`SimCamera` is a frame source with a frame rate and a latency: frame *k* is
captured at ``t0 + k/fps`` and delivered ``latency_s`` later; :func:`open_sim_source` is the
frame-source kind ``sim`` of the pose mapper's ``[position.source]`` table (an entry point of
``liva_fsw.frame_sources``).
"""
from __future__ import annotations

import math
import threading
import time
import zlib
from dataclasses import dataclass, fields
from functools import lru_cache
from typing import Callable

import numpy as np

from liva_fsw.core.config import ConfigError, Section
from liva_fsw.core.rotations import R_from_euler
from liva_fsw.drivers.camera_model import CameraModel
from liva_fsw.drivers.frames import Frame, FrameSource, check_source_keys, source_latency
from liva_fsw.drivers.pool_map import PoolMap

TruePose = Callable[[float], np.ndarray]


@dataclass
class TexturedPlane:
    """A rectangle in the pool frame: texel (i, j) (row i along ``v``, column j along ``u``) covers
    ``origin + [j, j+1) res u + [i, i+1) res v``.  One-sided: seen from the side ``normal`` points to."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    res: float
    texture: np.ndarray               # float32 radiance 0..255, level 0
    normal: np.ndarray | None = None
    name: str = ""

    def __post_init__(self):
        self.origin = np.asarray(self.origin, float)
        self.u = np.asarray(self.u, float)
        self.v = np.asarray(self.v, float)
        if self.normal is None:
            self.normal = -np.cross(self.u, self.v)
        self.size = (self.texture.shape[1] * self.res, self.texture.shape[0] * self.res)
        self.levels = [np.ascontiguousarray(self.texture, dtype=np.float32)]
        import cv2
        while min(self.levels[-1].shape) > 16 and len(self.levels) < 10:
            self.levels.append(cv2.pyrDown(self.levels[-1]))

    @classmethod
    def from_image(cls, image: np.ndarray, res: float, origin=(0.0, 0.0, 0.0), R=np.eye(3), name: str = ""):
        """An image (8-bit) laid in the plane z = 0 of a frame (R, origin): columns along x, rows along y;
        it reads as the image from the frame's -z side."""
        R = np.asarray(R, float)
        return cls(np.asarray(origin, float), R[:, 0], R[:, 1], res, image.astype(np.float32), None, name)


@dataclass
class SimCameraConfig:
    fps: float = 30.0
    latency_s: float = 0.06             # capture -> frame available
    exposure_s: float = 0.004
    attenuation_per_m: float = 0.12     # beam attenuation c [1/m]
    backscatter: float = 60.0           # radiance of the water column at infinity
    light_gain: float = 1.0
    vignetting: float = 0.35            # relative loss at the image corners
    caustics: float = 0.15              # amplitude of the moving caustic pattern
    blur_px: float = 0.6                # optical blur sigma [px]
    read_noise: float = 2.0             # [DN]
    shot_noise: float = 0.03            # variance per DN of signal
    blackout_prob: float = 0.02         # share of frames where nothing is visible
    seed: int = 1
    realtime: bool = True               # pace frames on the clock; False: as fast as asked (t0 + k/fps)

    @classmethod
    def from_section(cls, s) -> "SimCameraConfig":
        kw = {}
        for f in fields(cls):
            key = {"fps": "fps", "latency_s": "latency_s"}.get(f.name, f.name)
            if not s.has(key):
                continue
            if f.type in ("bool", bool):
                kw[f.name] = s.boolean(key)
            elif f.type in ("int", int):
                kw[f.name] = s.integer(key, lo=0)
            else:
                hi = 1.0 if f.name == "blackout_prob" else None
                kw[f.name] = s.number(key, lo=0.0, hi=hi, lo_open=f.name == "fps")
        return cls(**kw)


# ----------------------------------------------------------------------------------------------
# Textures
# ----------------------------------------------------------------------------------------------

DARK, LIGHT, TILE = 25.0, 230.0, 185.0


def _marker_bits(pool_map_dictionary: str, marker_id: int) -> np.ndarray:
    import cv2
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, pool_map_dictionary))
    n = d.markerSize + 2
    return cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1) > 127


def paint_marker(tex: np.ndarray, plane_origin, u, v, res, center, R, side, bits, ss: int = 4) -> None:
    """Rasterise one marker (code ``bits`` incl. border, white quiet zone of 1 cell) into ``tex``."""
    n = bits.shape[0]
    quiet = side / n
    half = side / 2 + quiet
    corners = center + np.array([[sx * half, sy * half, 0.0] for sx in (-1, 1) for sy in (-1, 1)]) @ R.T
    rel = corners - plane_origin
    a, b = rel @ u / res, rel @ v / res
    j0, j1 = int(max(0, math.floor(a.min()))), int(min(tex.shape[1], math.ceil(a.max())))
    i0, i1 = int(max(0, math.floor(b.min()))), int(min(tex.shape[0], math.ceil(b.max())))
    if j1 <= j0 or i1 <= i0:
        return
    off = (np.arange(ss) + 0.5) / ss
    jj = (np.arange(j0, j1)[:, None] + off[None, :]).reshape(-1) * res
    ii = (np.arange(i0, i1)[:, None] + off[None, :]).reshape(-1) * res
    rel = plane_origin - center
    ux, vx, uy, vy = float(u @ R[:, 0]), float(v @ R[:, 0]), float(u @ R[:, 1]), float(v @ R[:, 1])
    lx = float(rel @ R[:, 0]) + jj[None, :] * ux + ii[:, None] * vx       # (rows*ss, cols*ss)
    ly = float(rel @ R[:, 1]) + jj[None, :] * uy + ii[:, None] * vy
    cx = (lx + side / 2) / side * n
    cy = (side / 2 - ly) / side * n
    inside = (cx >= 0) & (cx < n) & (cy >= 0) & (cy < n)
    quiet_zone = (np.abs(lx) <= half) & (np.abs(ly) <= half)
    cxi = np.clip(cx.astype(np.int64), 0, n - 1)
    cyi = np.clip(cy.astype(np.int64), 0, n - 1)
    val = np.where(bits[cyi, cxi], LIGHT, DARK)
    cur = np.repeat(np.repeat(tex[i0:i1, j0:j1], ss, 0), ss, 1)
    out = np.where(inside, val, np.where(quiet_zone, LIGHT, cur))
    tex[i0:i1, j0:j1] = out.reshape(i1 - i0, ss, j1 - j0, ss).mean(axis=(1, 3))


def _tile_pattern(h: int, w: int, res: float, tile_m: float = 0.3, seed: int = 0) -> np.ndarray:
    """Pool tiles: a light background with dark grout lines and a little texture."""
    rng = np.random.default_rng(seed)
    tex = np.full((h, w), TILE, np.float32)
    grout = max(1, int(round(0.004 / res)))
    step = max(grout + 1, int(round(tile_m / res)))
    for k in range(0, h, step):
        tex[k:k + grout, :] = 140.0
    for k in range(0, w, step):
        tex[:, k:k + grout] = 140.0
    import cv2
    lo = rng.normal(0.0, 6.0, (max(2, h // 64), max(2, w // 64))).astype(np.float32)
    tex += cv2.resize(lo, (w, h), interpolation=cv2.INTER_CUBIC)
    return tex


def pool_planes(pool_map, res: float = 0.0025) -> list[TexturedPlane]:
    """Floor and walls of the pool box with every marker painted on them (cached per map); for a
    floor mosaic map (``feature_map.MosaicMap``), the mosaic laid on the floor."""
    if hasattr(pool_map, "image"):
        o = (pool_map.origin[0], pool_map.origin[1], pool_map.pool.floor_z)
        return [TexturedPlane.from_image(pool_map.image, pool_map.res, origin=o, name="mosaic")]
    return list(_pool_planes_cached(pool_map.source, id(pool_map), res, _MapKey(pool_map)))


class _MapKey:
    def __init__(self, m):
        self.m = m

    def __hash__(self):
        return hash((self.m.source, len(self.m.markers), self.m.marker_side, self.m.dictionary))

    def __eq__(self, other):
        return self.m is other.m


@lru_cache(maxsize=4)
def _pool_planes_cached(_src, _id, res, key: _MapKey):
    m = key.m
    pb = m.pool
    (x0, x1), (y0, y1), zs, zf = pb.x_range, pb.y_range, pb.surface_z, pb.floor_z
    ex, ey, ez = np.eye(3)
    specs = {
        "floor": ((x0, y0, zf), ex, ey, x1 - x0, y1 - y0, -ez),
        "north": ((x1, y0, zs), ey, ez, y1 - y0, zf - zs, -ex),
        "south": ((x0, y0, zs), ey, ez, y1 - y0, zf - zs, ex),
        "east": ((x0, y1, zs), ex, ez, x1 - x0, zf - zs, -ey),
        "west": ((x0, y0, zs), ex, ez, x1 - x0, zf - zs, ey),
    }
    planes = {}
    for name, (o, u, v, wu, hv, n) in specs.items():
        w, h = int(math.ceil(wu / res)), int(math.ceil(hv / res))
        # a seed that is the same in every process (str hash() is salted per process, which made
        # the rendered walls, and every camera figure, differ from run to run)
        tex = _tile_pattern(h, w, res, seed=zlib.crc32(name.encode()) % 1000)
        planes[name] = (np.array(o, float), u, v, tex, n)
    bits_cache = {}
    for mk in m.markers.values():
        face = pb.face_of(mk)
        if face is None:
            raise ValueError(f"{m.source}: marker {mk.id} at {mk.position.tolist()} does not lie flat on the "
                             f"pool floor or a wall, so the simulator cannot draw it")
        o, u, v, tex, _n = planes[face]
        if mk.id not in bits_cache:
            bits_cache[mk.id] = _marker_bits(m.dictionary, mk.id)
        paint_marker(tex, o, u, v, res, mk.position, mk.R, mk.side, bits_cache[mk.id])
    return tuple(TexturedPlane(o, u, v, res, tex, n, name) for name, (o, u, v, tex, n) in planes.items())


# ----------------------------------------------------------------------------------------------
# Renderer
# ----------------------------------------------------------------------------------------------

class Renderer:
    """Ray-cast renderer of textured planes through a calibrated (distorting) camera."""

    def __init__(self, camera: CameraModel, planes: list[TexturedPlane], config: SimCameraConfig | None = None):
        import cv2
        self.camera = camera
        self.planes = planes
        self.cfg = config or SimCameraConfig()
        w, h = camera.width, camera.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pix = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)
        und = cv2.undistortPoints(pix, camera.K, camera.dist, None, None, None, crit).reshape(-1, 2)
        self.dirs = np.concatenate([und, np.ones((und.shape[0], 1))], 1).astype(np.float32)   # (N, 3) camera frame
        self.shape = (h, w)
        r2 = ((u - w / 2) ** 2 + (v - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        self.vignette = (1.0 - self.cfg.vignetting * r2).astype(np.float32)
        self._coarse = np.ravel_multi_index(np.meshgrid(np.arange(0, h, 8), np.arange(0, w, 8), indexing="ij"),
                                            (h, w)).ravel()
        self.f = float(camera.K[0, 0])

    def radiance(self, R_pc: np.ndarray, p_c: np.ndarray, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Scene radiance (float32, HxW) and range [m] (inf where no plane) for a camera pose."""
        import cv2
        h, w = self.shape
        D = self.dirs @ R_pc.T.astype(np.float32)          # (N, 3) pool frame
        best = np.full(D.shape[0], np.inf, np.float32)
        owner = np.full(D.shape[0], -1, np.int16)
        hits = []
        for k, pl in enumerate(self.planes):
            n = pl.normal.astype(np.float32)
            num = float(n @ (pl.origin - p_c))
            if num >= 0:            # camera behind the plane's visible side
                continue
            # coarse test first: does any ray hit inside the rectangle?
            if not self._hits(pl, D[self._coarse], p_c, n, num).any():
                if not self._hits(pl, D[self._corner_idx()], p_c, n, num).any():
                    continue
            den = D @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.where(den < -1e-6, num / den, np.inf).astype(np.float32)
            rel0 = (p_c - pl.origin).astype(np.float32)
            a = rel0 @ pl.u.astype(np.float32) + s * (D @ pl.u.astype(np.float32))
            b = rel0 @ pl.v.astype(np.float32) + s * (D @ pl.v.astype(np.float32))
            ok = np.isfinite(s) & (a >= 0) & (a < pl.size[0]) & (b >= 0) & (b < pl.size[1]) & (s < best)
            best = np.where(ok, s, best)
            owner = np.where(ok, k, owner)
            hits.append((k, pl, a, b, s))
        out = np.zeros(D.shape[0], np.float32)
        for k, pl, a, b, s in hits:
            mine = owner == k
            if not mine.any():
                continue
            footprint = float(np.median(s[mine])) / self.f
            lev = int(np.clip(math.floor(math.log2(max(footprint / pl.res, 1.0))), 0, len(pl.levels) - 1))
            # texel i of level L (pyrDown) is centred on level-0 texel 2^L i, i.e. at (2^L i + 0.5) res
            k = 1.0 / (2 ** lev)
            mx = np.where(mine, (a / pl.res - 0.5) * k, -10.0).astype(np.float32).reshape(h, w)
            my = np.where(mine, (b / pl.res - 0.5) * k, -10.0).astype(np.float32).reshape(h, w)
            samp = cv2.remap(pl.levels[lev], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            if self.cfg.caustics > 0:
                ph = 2 * math.pi * t
                a = np.where(mine, a, 0.0)
                b = np.where(mine, b, 0.0)
                caus = 1.0 + self.cfg.caustics * (np.sin(a * 7.1 + 0.9 * ph) * np.sin(b * 5.3 - 0.7 * ph)
                                                  + 0.5 * np.sin((a + b) * 11.0 + 1.3 * ph)) / 1.5
                samp = samp * np.where(mine, caus, 1.0).astype(np.float32).reshape(h, w)
            out = np.where(mine, samp.ravel(), out)
        return out.reshape(h, w), best.reshape(h, w)

    def _corner_idx(self):
        h, w = self.shape
        return np.array([0, w - 1, (h - 1) * w, h * w - 1, (h // 2) * w + w // 2])

    @staticmethod
    def _hits(pl, D, p_c, n, num):
        den = D @ n
        front = den < -1e-6
        s = num / np.where(front, den, -1.0)
        q = (p_c - pl.origin)[None, :] + s[:, None] * D
        a, b = q @ pl.u, q @ pl.v
        return front & (a >= 0) & (a < pl.size[0]) & (b >= 0) & (b < pl.size[1])

    def render(self, R_pc: np.ndarray, p_c: np.ndarray, *, t: float = 0.0, rng: np.random.Generator | None = None,
               motion_px: tuple[float, float] = (0.0, 0.0), blackout: bool = False) -> np.ndarray:
        """An 8-bit grey frame as the camera would deliver it."""
        import cv2
        cfg = self.cfg
        rng = rng or np.random.default_rng(cfg.seed)
        h, w = self.shape
        if blackout:
            img = np.full((h, w), cfg.backscatter * 0.3, np.float32)
        else:
            L, rng_m = self.radiance(R_pc, p_c, t)
            trans = np.exp(-cfg.attenuation_per_m * np.where(np.isfinite(rng_m), rng_m, 1e3)).astype(np.float32)
            img = cfg.light_gain * L * trans * self.vignette + cfg.backscatter * (1.0 - trans)
        if cfg.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), cfg.blur_px)
        mlen = math.hypot(*motion_px)
        if mlen > 0.5:
            n = int(math.ceil(mlen)) | 1
            k = np.zeros((n, n), np.float32)
            c = n // 2
            for s in np.linspace(-0.5, 0.5, 4 * n):
                k[int(round(c + s * motion_px[1])), int(round(c + s * motion_px[0]))] += 1
            img = cv2.filter2D(img, -1, k / k.sum())
        sigma = np.sqrt(cfg.read_noise ** 2 + cfg.shot_noise * np.maximum(img, 0))
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
        return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def camera_pose(eta: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Body pose eta = [x, y, z, phi, theta, psi] -> camera rotation (camera -> pool) and position."""
    R_pb = R_from_euler(eta[3:6])
    return R_pb @ camera.mount_R, np.asarray(eta[:3], float) + R_pb @ camera.mount_position


class SimCamera(FrameSource):
    """Frames of the pool map rendered from ``true_pose(t) -> eta (6,)`` at ``fps`` with ``latency_s``.

    ``realtime=True``: frame k is captured at ``t0 + k/fps`` on the clock and handed out
    ``latency_s`` later (``read`` sleeps until then; frames that are overdue are skipped, as a
    camera drops them).  ``realtime=False``: every ``read`` returns the next frame at once (for
    benchmarks and lock-step simulation on simulated time)."""

    def __init__(self, camera: CameraModel, pool_map: PoolMap | None, true_pose: TruePose,
                 config: SimCameraConfig | None = None, *, planes: list[TexturedPlane] | None = None,
                 t0: float | None = None, clock=time.monotonic, sleep=time.sleep):
        super().__init__(clock)
        self.cfg = config or SimCameraConfig()
        self.camera = camera
        self.pool_map = pool_map
        self.true_pose = true_pose
        self._planes = planes
        self._t0 = t0
        self._k = 0
        self.sleep = sleep
        self.rng = np.random.default_rng(self.cfg.seed)
        self.renderer: Renderer | None = None
        self.skipped = 0
        self._stop = threading.Event()

    def _open(self) -> None:
        planes = self._planes if self._planes is not None else pool_planes(self.pool_map)
        self.renderer = Renderer(self.camera, planes, self.cfg)
        if self._t0 is None:
            self._t0 = self.clock()
        self._stop.clear()

    def _close(self) -> None:
        self._stop.set()

    def capture_time(self, k: int) -> float:
        return self._t0 + k / self.cfg.fps

    def read(self, timeout: float = 1.0) -> Frame | None:
        if self.renderer is None:
            raise RuntimeError("SimCamera.read() before open()")
        cfg = self.cfg
        if cfg.realtime:
            now = self.clock()
            # newest frame whose delivery time has passed, or the next one to come
            k_due = math.floor((now - cfg.latency_s - self._t0) * cfg.fps)
            if k_due > self._k:
                self.skipped += k_due - self._k
                self._k = k_due
            deliver = self.capture_time(self._k) + cfg.latency_s
            wait = deliver - now
            if wait > timeout:
                self._stop.wait(timeout)
                return None
            if wait > 0:
                self._stop.wait(wait) if self.sleep is time.sleep else self.sleep(wait)
        t = self.capture_time(self._k)
        self._k += 1
        return self.frame_at(t, self._k - 1)

    def frame_at(self, t: float, index: int = 0) -> Frame:
        """Render the frame captured at ``t`` (the exposure is centred on t)."""
        cfg = self.cfg
        eta = np.asarray(self.true_pose(t), float)
        if eta.shape != (6,) or not np.all(np.isfinite(eta)):
            raise ValueError(f"SimCamera: true_pose({t:.3f}) must return 6 finite numbers, got {eta!r}")
        R_pc, p_c = camera_pose(eta, self.camera)
        motion = (0.0, 0.0)
        if cfg.exposure_s > 0:
            e0 = np.asarray(self.true_pose(t - cfg.exposure_s / 2), float)
            e1 = np.asarray(self.true_pose(t + cfg.exposure_s / 2), float)
            motion = self._motion_px(e0, e1, p_c)
        blackout = bool(self.rng.random() < cfg.blackout_prob)
        img = self.renderer.render(R_pc, p_c, t=t, rng=self.rng, motion_px=motion, blackout=blackout)
        self.frames += 1
        return Frame(t, img, index, truth=eta, info={"blackout": blackout})

    def _motion_px(self, e0, e1, p_c) -> tuple[float, float]:
        """Image displacement of the scene point under the image centre during the exposure."""
        import cv2
        R0, c0 = camera_pose(e0, self.camera)
        R1, c1 = camera_pose(e1, self.camera)
        ray = R0[:, 2]
        floor = self.pool_map.pool.floor_z if self.pool_map is not None else p_c[2] + 2.0
        s = (floor - c0[2]) / ray[2] if abs(ray[2]) > 1e-3 else 2.0
        X = c0 + max(s, 0.1) * ray
        out = []
        for R, c in ((R0, c0), (R1, c1)):
            rvec, _ = cv2.Rodrigues(R.T)
            p, _ = cv2.projectPoints(X.reshape(1, 3), rvec, -R.T @ c, self.camera.K, self.camera.dist)
            out.append(p.reshape(2))
        d = out[1] - out[0]
        return (float(d[0]), float(d[1])) if np.all(np.isfinite(d)) and np.hypot(*d) < 200 else (0.0, 0.0)


def open_sim_source(spec: dict, *, file=None, camera: CameraModel | None = None, pool_map=None,
                    true_pose: TruePose | None = None, clock=time.monotonic) -> SimCamera:
    """The frame-source kind ``sim`` (``{kind = "sim", fps, latency_s, blackout_prob, ...}``: the
    :class:`SimCameraConfig` fields): frames rendered from ``true_pose(t) -> eta``, which the
    simulator passes."""
    check_source_keys(spec, {"kind"} | set(SimCameraConfig.__dataclass_fields__), "sim", file)
    s = Section(spec, file, "source.")
    source_latency(s)
    if true_pose is None:
        raise ConfigError(file, "source.kind", spec.get("kind"),
                          "'sim' needs a true_pose(t) -> eta callable from the simulator (pass true_pose=...)")
    return SimCamera(camera, pool_map, true_pose, SimCameraConfig.from_section(s), clock=clock)


def charuco_views(camera: CameraModel, spec=None, *, n: int = 20, seed: int = 0, max_tilt_deg: float = 35.0,
                  distance_m=(0.35, 0.6), offset_m: float = 0.15, res: float = 0.0005) -> list[np.ndarray]:
    """Rendered views of a ChArUco board (``liva_fsw.calib.intrinsics.BoardSpec``) as a calibration session
    would take them: tilted up to ``max_tilt_deg`` both ways, rolled +-20 deg, ``distance_m`` away,
    moved ``offset_m`` across the view so the board reaches into the image corners."""
    from liva_fsw.calib.intrinsics import BoardSpec
    spec = spec or BoardSpec()
    margin = 40
    img = spec.image(1 / res, margin_px=margin)
    plane = TexturedPlane.from_image(img, res, origin=(-margin * res, -margin * res, 0.0), name="charuco")
    rend = Renderer(camera, [plane], SimCameraConfig(caustics=0.0, attenuation_per_m=0.0, vignetting=0.1))
    rng = np.random.default_rng(seed)
    centre = np.array([spec.squares_x * spec.square_m / 2, spec.squares_y * spec.square_m / 2, 0.0])
    out = []
    for k in range(n):
        tilt = rng.uniform(-max_tilt_deg, max_tilt_deg, 2)
        R_pc = R_from_euler(np.radians([tilt[0], tilt[1], rng.uniform(-20, 20)]))
        d = rng.uniform(*distance_m)
        off = rng.uniform(-offset_m, offset_m, 2)
        p_c = centre - d * R_pc[:, 2] + off[0] * R_pc[:, 0] + off[1] * R_pc[:, 1]
        out.append(rend.render(R_pc, p_c, rng=np.random.default_rng(seed * 1000 + k)))
    return out


# ----------------------------------------------------------------------------------------------
# Rendering in a separate process
# ----------------------------------------------------------------------------------------------

RENDER_START_TIMEOUT_S = 120.0     # building the textured pool (seconds on a loaded machine) + imports
RENDER_FRAME_TIMEOUT_S = 10.0      # one frame; a render process that takes longer is stuck


class RenderError(RuntimeError):
    """The render process failed (its message says why) or stopped answering."""


def _render_main(conn, shm_name: str, camera: CameraModel, pool_map, config: "SimCameraConfig") -> None:
    """The render process: a :class:`SimCamera` that renders each requested capture
    ``(t, eta, eta_dot, index)`` into the shared image buffer and answers with what it cost."""
    from multiprocessing import shared_memory
    shm = None
    try:
        import cv2
        cv2.setNumThreads(1)
        shm = shared_memory.SharedMemory(name=shm_name)
        img = np.ndarray((camera.height, camera.width), np.uint8, buffer=shm.buf)
        pose = [0.0, np.zeros(6), np.zeros(6)]
        t0 = time.perf_counter()
        src = SimCamera(camera, pool_map, lambda t: pose[1] + pose[2] * (t - pose[0]), config, t0=0.0)
        src.open()
        # the first frame costs ~10x the others (first-touch of the buffers): paid here, with a
        # throw-away noise stream so the camera's own stream is not consumed
        R_pc, p_c = camera_pose(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), camera)
        src.renderer.render(R_pc, p_c, rng=np.random.default_rng(0))
        conn.send(("ready", time.perf_counter() - t0))
    except BaseException as exc:      # noqa: BLE001 - said to the parent, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        if shm is not None:
            shm.close()
        return
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):   # the parent is gone
                return
            if msg[0] == "stop":
                return
            _, t, eta, eta_dot, index = msg
            try:
                w0, c0 = time.perf_counter(), time.thread_time()
                pose[:] = [float(t), np.asarray(eta, float), np.asarray(eta_dot, float)]
                f = src.frame_at(float(t), int(index))
                img[:] = f.image
                conn.send(("frame", int(index), bool(f.info.get("blackout")),
                           time.thread_time() - c0, time.perf_counter() - w0))
            except Exception as exc:  # noqa: BLE001 - one bad frame is said, the process lives on
                conn.send(("frame_error", int(index), f"{type(exc).__name__}: {exc}"))
    finally:
        del img
        shm.close()
        src.close()


class RenderProcess:
    """A :class:`SimCamera` rendering in a process of its own, so that the ~50 ms of CPU a
    640x480 frame costs (``liva-fsw bench pose``: ``render_*``) neither holds the flight
    process's GIL nor stalls its 1 kHz loop: a real camera's exposure and readout cost the flight
    computer nothing either.  ``render(t, eta, eta_dot, index)`` sends one capture (the true pose
    at t and its rate, for the motion blur) and blocks -- releasing the GIL -- until the image is
    in the shared-memory buffer; it returns the :class:`~liva_fsw.drivers.frames.Frame`, stamped
    at capture, with ``info`` = ``blackout``, ``render_cpu_s``, ``render_wall_s``.  The process
    is started with ``spawn`` (a fork of a process with threads is unsafe) and exits when the
    pipe closes, so it never outlives its parent.  As with every ``spawn``ed process, a script of
    your own that uses it (the ``camera-sim`` driver in real time) needs the
    ``if __name__ == "__main__":`` guard: the child imports the parent's main module."""

    def __init__(self, camera: CameraModel, pool_map, config: SimCameraConfig | None = None, *,
                 start_timeout_s: float = RENDER_START_TIMEOUT_S):
        self.camera, self.pool_map = camera, pool_map
        self.cfg = config or SimCameraConfig()
        self.start_timeout_s = float(start_timeout_s)
        self._proc = None
        self._conn = None
        self._shm = None
        self._lock = threading.Lock()
        self.build_s: float | None = None
        self.frames = 0

    def start(self) -> "RenderProcess":
        import multiprocessing as mp
        from multiprocessing import shared_memory
        ctx = mp.get_context("spawn")
        w, h = self.camera.width, self.camera.height
        self._shm = shared_memory.SharedMemory(create=True, size=w * h)
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_render_main, name="sim-camera-render", daemon=True,
                                 args=(child, self._shm.name, self.camera, self.pool_map, self.cfg))
        self._proc.start()
        child.close()
        try:
            msg = self._recv(self.start_timeout_s, "to start")
        except BaseException:
            self.close()
            raise
        if msg[0] != "ready":
            self.close()
            raise RenderError(f"simulated camera: the render process failed to start: {msg[1]}")
        self.build_s = float(msg[1])
        return self

    def _recv(self, timeout: float, what: str):
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise RenderError(f"simulated camera: the render process did not answer {what} within {timeout:g} s")
            try:
                if self._conn.poll(min(left, 0.5)):
                    return self._conn.recv()
            except (EOFError, OSError) as exc:
                raise RenderError(f"simulated camera: the render process ended "
                                  f"(exit code {self._proc.exitcode if self._proc else None})") from exc
            if self._proc is not None and not self._proc.is_alive() and not self._conn.poll(0):
                raise RenderError(f"simulated camera: the render process ended (exit code {self._proc.exitcode})")

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def render(self, t: float, eta: np.ndarray, eta_dot: np.ndarray, index: int) -> Frame:
        with self._lock:
            if self._conn is None:
                raise RenderError("simulated camera: the render process is not running")
            self._conn.send(("frame", float(t), np.asarray(eta, float), np.asarray(eta_dot, float), int(index)))
            msg = self._recv(RENDER_FRAME_TIMEOUT_S, f"frame {index}")
            if msg[0] == "frame_error":
                raise RenderError(f"simulated camera: frame {msg[1]}: {msg[2]}")
            w, h = self.camera.width, self.camera.height
            img = np.ndarray((h, w), np.uint8, buffer=self._shm.buf).copy()
            self.frames += 1
        return Frame(float(t), img, int(index), truth=np.asarray(eta, float),
                     info={"blackout": msg[2], "render_cpu_s": msg[3], "render_wall_s": msg[4]})

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.send(("stop",))
            except (OSError, ValueError):
                pass
        if self._proc is not None:
            self._proc.join(2.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(2.0)
            self._proc = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._shm is not None:
            self._shm.close()
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
            self._shm = None
