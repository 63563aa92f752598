"""Camera model: intrinsics, distortion and mounting, and the camera file that holds them.

Camera file (TOML, see ``liva_fsw/data/camera.toml``; ``liva-fsw calib camera`` writes one)::

    [camera]
    width_px = 640
    height_px = 480
    fx_px = 520.0 ; fy_px = 520.0 ; cx_px = 319.5 ; cy_px = 239.5
    distortion = [k1, k2, p1, p2, k3]        # OpenCV's radial-tangential model
    [mount]                                  # where the camera sits on the vehicle (body frame)
    position_m = [0.15, 0.0, 0.10]           # optical centre, body frame (x fwd, y stbd, z down)
    rpy_deg = [0.0, 0.0, 90.0]               # camera frame (x right, y down, z optical axis) -> body
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from liva_fsw.core.config import ConfigError, Section, data_path, load_toml, toml_comments, toml_text
from liva_fsw.core.rotations import R_from_euler, euler_from_R


@dataclass(frozen=True)
class CameraModel:
    width: int
    height: int
    K: np.ndarray                 # 3x3 camera matrix
    dist: np.ndarray              # (5,) or more OpenCV distortion coefficients
    mount_position: np.ndarray    # optical centre in the body frame [m]
    mount_R: np.ndarray           # camera frame -> body frame
    rms_px: float | None = None   # reprojection error of the calibration that produced it
    source: str = "<memory>"

    def scaled(self, width: int, height: int) -> "CameraModel":
        """The same lens on a sensor mode of another size: focal length scales with width, the
        principal point stays at the same place relative to the centre (a crop if the aspect differs)."""
        s = width / self.width
        K = self.K.copy()
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 2] = (self.K[0, 2] + 0.5 - self.width / 2) * s + width / 2 - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5 - self.height / 2) * s + height / 2 - 0.5
        return replace(self, width=int(width), height=int(height), K=K)

    def to_toml(self, header: str = "") -> str:
        """The camera file (read by :func:`parse_camera`), after ``header`` as comment lines."""
        rpy = np.degrees(euler_from_R(self.mount_R))
        cam = {"width_px": int(self.width), "height_px": int(self.height),
               "fx_px": round(float(self.K[0, 0]), 6), "fy_px": round(float(self.K[1, 1]), 6),
               "cx_px": round(float(self.K[0, 2]), 6), "cy_px": round(float(self.K[1, 2]), 6),
               "distortion": [float(f"{v:.9g}") for v in self.dist]}
        if self.rms_px is not None:
            cam["rms_px"] = round(float(self.rms_px), 4)
        mount = {"position_m": [float(f"{v:.6g}") for v in self.mount_position],
                 "rpy_deg": [float(f"{v + 0.0:.6g}") + 0.0 for v in rpy]}
        text = toml_text({"camera": cam}) + "\n" + toml_text(
            {"mount": mount}, "Camera mounting on the vehicle: belongs with the vehicle description (see docs/camera.md).")
        return toml_comments(header) + "\n" + text if header else text


def load_camera(path: str | Path | None = None) -> CameraModel:
    """Read and validate a camera file (default: the shipped ``liva_fsw/data/camera.toml``)."""
    path = Path(path) if path is not None else data_path("camera.toml")
    return parse_camera(load_toml(path), path)


def parse_camera(doc: dict, file: str | Path | None = "<camera>") -> CameraModel:
    root = Section(doc, file)
    c = root.sub("camera")
    w = c.integer("width_px", lo=16, hi=16384)
    h = c.integer("height_px", lo=16, hi=16384)
    fx = c.number("fx_px", lo=1.0, hi=1e5)
    fy = c.number("fy_px", lo=1.0, hi=1e5)
    cx = c.number("cx_px", lo=0.0, hi=float(w))
    cy = c.number("cy_px", lo=0.0, hi=float(h))
    dist = c.vector("distortion", None, lo=-100.0, hi=100.0)
    if len(dist) not in (4, 5, 8, 12, 14):
        raise ConfigError(file, "camera.distortion", dist.tolist(), "4, 5, 8, 12 or 14 OpenCV distortion coefficients")
    rms = c.number("rms_px", None, lo=0.0, hi=100.0) if c.has("rms_px") else None
    m = root.sub("mount")
    pos = m.vector("position_m", 3, lo=-10.0, hi=10.0)
    rpy = np.radians(m.vector("rpy_deg", 3, lo=-360.0, hi=360.0))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    root.finish()
    return CameraModel(w, h, K, dist, pos, R_from_euler(rpy), rms, str(file))
