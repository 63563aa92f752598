"""The vehicle description: Table 1 parameters, thruster geometry, allocation and thruster map,
all from the vehicle file (default: ``liva_fsw/data/vehicle.toml``)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liva_fsw.core.allocation import Allocator, configuration_matrix
from liva_fsw.core.config import ConfigError, Section, data_path, load_toml
from liva_fsw.core.model import RigidBodyParams
from liva_fsw.core.thruster import ThrusterModel, load_thruster_model


@dataclass
class Vehicle:
    path: Path
    params: RigidBodyParams
    thruster_names: tuple[str, ...]
    positions_m: np.ndarray      # (n, 3) body frame
    directions: np.ndarray       # (n, 3) unit force vectors for positive thrust
    allocator: Allocator
    thrusters: ThrusterModel
    doc: dict

    @property
    def P(self) -> np.ndarray:
        return self.allocator.P

    @property
    def K_T(self) -> np.ndarray:
        return self.allocator.K_T


def load_vehicle(path: str | Path | None = None, thruster_calibration: str | Path | None = None) -> Vehicle:
    """Load and validate a vehicle file; ``thruster_calibration`` overrides its calibration path."""
    path = Path(path) if path is not None else data_path("vehicle.toml")
    raw = load_toml(path)
    doc = Section(raw, path)
    params = RigidBodyParams.from_section(doc)
    names, pos, dirs = [], [], []
    for sec in doc.sub_list("thruster"):
        name = sec.string("name")
        if name in names:
            raise ConfigError(path, sec._key("name"), name, "a unique thruster name")
        names.append(name)
        pos.append(sec.vector("position_m", 3, lo=-2, hi=2))
        if sec.has("direction_deg") == sec.has("axis"):
            raise ConfigError(path, sec._key("direction_deg"), sec.raw("direction_deg", None),
                              "exactly one of direction_deg (horizontal) or axis (unit vector)")
        if sec.has("direction_deg"):
            a = np.radians(sec.number("direction_deg", lo=-360, hi=360))
            # eq. 24 convention: positive thrust of T1 (a = pi/4) is [cos a, -sin a, 0]
            dirs.append(np.array([np.cos(a), -np.sin(a), 0.0]))
        else:
            ax = sec.vector("axis", 3)
            if np.linalg.norm(ax) < 1e-9:
                raise ConfigError(path, sec._key("axis"), ax.tolist(), "a non-zero vector")
            dirs.append(ax / np.linalg.norm(ax))
    if len(names) != 6:
        raise ConfigError(path, "thruster", len(names), "exactly 6 thrusters (a 6x6 P, eq. 21)")
    pos_a, dir_a = np.array(pos), np.array(dirs)
    P = configuration_matrix(pos_a, dir_a)
    allocator = Allocator.from_section(doc, P)
    cal_file = path.parent / doc.sub("thruster_model").string("calibration")
    cal = thruster_calibration if thruster_calibration is not None else cal_file
    thrusters = load_thruster_model(cal, tuple(names))
    doc.finish()              # a key no one read (a misspelling) is an error, not a default
    return Vehicle(path, params, tuple(names), pos_a, dir_a, allocator, thrusters, raw)
