"""The pool map: where the fiducial markers are, in the pool's NED frame.

A map file (TOML) describes the pool box and every ArUco marker laid in it::

    [map]
    kind = "aruco"
    dictionary = "DICT_4X4_1000"     # an OpenCV predefined dictionary (cv2.aruco.DICT_*)
    marker_side_m = 0.20             # side of the black square (the printed code), metres

    [pool]                           # the pool box in the pool frame (NED, z down)
    x_range_m = [-5.0, 5.0]          # walls at x = -5 (south) and x = +5 (north)
    y_range_m = [-5.0, 5.0]          # walls at y = -5 (west)  and y = +5 (east)
    floor_z_m = 1.1                  # the floor plane z = floor_z_m
    surface_z_m = -2.9               # the water surface (floor_z_m - depth)

    [[marker]]
    id = 0
    position_m = [x, y, z]           # centre of the marker, pool frame
    rpy_deg = [180.0, 0.0, 0.0]      # marker frame -> pool frame, ZYX (R = Rz(yaw) Ry(pitch) Rx(roll))
    # side_m = 0.30                  # optional: this marker's own side

The *marker frame* is OpenCV's: x to the right of the printed code, y up the printed code, z out of
the printed face toward the viewer; its corners (top-left, top-right, bottom-right, bottom-left, the
order ``ArucoDetector`` returns) are at (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2).  A marker
lying face up on the floor with its top toward pool -y has ``rpy_deg = [180, 0, yaw]``; see
``docs/camera.md`` for walls.

:func:`floor_grid` generates the common case (a regular grid on the floor) and :func:`write_map`
writes it out; ``liva-fsw calib pool-map`` does both and prints the sheets.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liva_fsw.core.config import ConfigError, Section, data_path, load_toml, toml_comments, toml_text
from liva_fsw.core.rotations import R_from_euler, euler_from_R

#: Faces of the pool box: the floor (z = floor_z) and the walls north (x = x_max), south (x = x_min),
#: east (y = y_max) and west (y = y_min).
FACES = ("floor", "north", "south", "east", "west")


# A marker's rpy_deg (roll, pitch, yaw) are ZYX Euler angles: R = Rz(yaw) Ry(pitch) Rx(roll), Fossen's
# R_b^n (eq. 2) with the marker frame as the body: liva_fsw.core.rotations.R_from_euler / euler_from_R.

# Marker-frame rotations for markers facing into the pool on each face.  Floor: face up, code top
# toward pool -y.  Walls: code top up (toward the surface).  rpy_deg of each: euler_from_R(FACE_ROTATIONS[f]).
FACE_ROTATIONS: dict[str, np.ndarray] = {
    # columns: marker x, marker y, marker z expressed in the pool frame
    "floor": np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]).T,
    "north": np.array([[0, 1.0, 0], [0, 0, -1.0], [-1.0, 0, 0]]).T,
    "south": np.array([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]]).T,
    "east": np.array([[-1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]]).T,
    "west": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]).T,
}


@dataclass(frozen=True)
class Marker:
    id: int
    position: np.ndarray      # centre, pool frame [m]
    R: np.ndarray             # marker frame -> pool frame
    side: float               # [m]

    def corners(self) -> np.ndarray:
        """(4, 3) corners in the pool frame, in ArucoDetector order (TL, TR, BR, BL)."""
        h = self.side / 2.0
        local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
        return self.position + local @ self.R.T


@dataclass(frozen=True)
class PoolBox:
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    floor_z: float
    surface_z: float

    def face_of(self, m: Marker, tol: float = 1e-3) -> str | None:
        """Which face of the box the marker lies on (flat against it, inside its extent), or None."""
        n = m.R[:, 2]
        c = m.corners()
        (x0, x1), (y0, y1), z0, z1 = self.x_range, self.y_range, self.surface_z, self.floor_z
        inside = (c[:, 0] >= x0 - tol).all() and (c[:, 0] <= x1 + tol).all() and \
                 (c[:, 1] >= y0 - tol).all() and (c[:, 1] <= y1 + tol).all() and \
                 (c[:, 2] >= z0 - tol).all() and (c[:, 2] <= z1 + tol).all()
        if not inside:
            return None
        checks = {"floor": (2, z1, np.array([0, 0, -1.0])), "north": (0, x1, np.array([-1.0, 0, 0])),
                  "south": (0, x0, np.array([1.0, 0, 0])), "east": (1, y1, np.array([0, -1.0, 0])),
                  "west": (1, y0, np.array([0, 1.0, 0]))}
        for face, (axis, value, normal) in checks.items():
            if np.all(np.abs(c[:, axis] - value) <= tol) and float(n @ normal) > 1 - 1e-6:
                return face
        return None


@dataclass(frozen=True)
class PoolMap:
    dictionary: str
    marker_side: float
    pool: PoolBox
    markers: dict[int, Marker]
    source: str = "<memory>"

    def aruco_dictionary(self):
        import cv2
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def object_points(self, ids) -> tuple[np.ndarray, np.ndarray]:
        """Pool-frame corners of the given ids -> ((4k, 3) points, (k,) mask of ids in the map)."""
        known = np.array([int(i) in self.markers for i in ids], dtype=bool)
        pts = [self.markers[int(i)].corners() for i, k in zip(ids, known) if k]
        return (np.concatenate(pts) if pts else np.zeros((0, 3))), known


def _dictionary_info(name: str) -> int | None:
    """Number of ids of an OpenCV predefined ArUco dictionary, or None if unknown."""
    import cv2
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        return None
    try:
        d = cv2.aruco.getPredefinedDictionary(code)
    except cv2.error:
        return None
    return int(d.bytesList.shape[0])


def load_map(path: str | Path | None = None) -> PoolMap:
    """Read and validate a pool map file (default: the shipped ``liva_fsw/data/pool_map.toml``)."""
    path = Path(path) if path is not None else data_path("pool_map.toml")
    return parse_map(load_toml(path), path)


def _pool_box(root: Section, file) -> PoolBox:
    p = root.sub("pool")
    xr = p.vector("x_range_m", 2, lo=-10000.0, hi=10000.0)
    yr = p.vector("y_range_m", 2, lo=-10000.0, hi=10000.0)
    for key, r in (("x_range_m", xr), ("y_range_m", yr)):
        if not r[1] > r[0]:
            raise ConfigError(file, f"pool.{key}", r.tolist(), "[min, max] with max > min")
    floor_z = p.number("floor_z_m", lo=-10000.0, hi=10000.0)
    surface_z = p.number("surface_z_m", lo=-10000.0, hi=10000.0)
    if not surface_z < floor_z:
        raise ConfigError(file, "pool.surface_z_m", surface_z, f"a number < pool.floor_z_m ({floor_z:g}): z points down")
    return PoolBox((float(xr[0]), float(xr[1])), (float(yr[0]), float(yr[1])), floor_z, surface_z)


def load_pool_box(path: str | Path) -> PoolBox:
    """Only the ``[pool]`` box of a map file (the daemon checks waypoints against it)."""
    path = Path(path)
    return _pool_box(Section(load_toml(path), path), path)


def parse_map(doc: dict, file: str | Path | None = "<map>") -> PoolMap:
    """Validate a parsed map document; every error names file, key, value and what is allowed."""
    root = Section(doc, file)
    m = root.sub("map")
    kind = m.string("kind", "aruco", choices=["aruco"])
    del kind
    dict_name = m.string("dictionary")
    n_ids = _dictionary_info(dict_name)
    if n_ids is None:
        raise ConfigError(file, "map.dictionary", dict_name,
                          "an OpenCV predefined ArUco dictionary name such as DICT_4X4_1000, DICT_5X5_250, DICT_APRILTAG_36h11")
    side = m.number("marker_side_m", lo=0.01, hi=5.0)
    pool = _pool_box(root, file)
    markers: dict[int, Marker] = {}
    entries = root.sub_list("marker") if root.has("marker") else []
    if not entries:
        raise ConfigError(file, "marker", "<missing>", "at least one [[marker]] table")
    first_key: dict[int, str] = {}
    for sec in entries:
        mid = sec.integer("id", lo=0, hi=n_ids - 1)
        if mid in markers:
            raise ConfigError(file, f"{sec.prefix}id", mid,
                              f"a unique id (id {mid} is already used by {first_key[mid]})")
        pos = sec.vector("position_m", 3)
        rpy = np.radians(sec.vector("rpy_deg", 3, lo=-360.0, hi=360.0))
        s = sec.number("side_m", side, lo=0.01, hi=5.0)
        mk = Marker(mid, pos, R_from_euler(rpy), s)
        where = sec.prefix.rstrip(".")
        _check_marker_in_pool(file, where, mk, pool)
        markers[mid] = mk
        first_key[mid] = where
    # Overlapping markers cannot both be printed: reject centres closer than a side.
    ids = sorted(markers)
    P = np.array([markers[i].position for i in ids])
    if len(ids) > 1:
        from scipy.spatial import cKDTree
        tree = cKDTree(P)
        for a, b in sorted(tree.query_pairs(r=max(mk.side for mk in markers.values()) * 0.999)):
            ma, mb = markers[ids[a]], markers[ids[b]]
            if np.linalg.norm(ma.position - mb.position) < 0.5 * (ma.side + mb.side) * 0.999:
                raise ConfigError(file, f"{first_key[ids[b]]}.position_m", mb.position.tolist(),
                                  f"a position that does not overlap marker {ids[a]} at {ma.position.tolist()} "
                                  f"(centres must be at least one side apart)")
    root.finish()             # a misspelt key (rpy_dg, side_mm) is an error, never a silent default
    return PoolMap(dict_name, side, pool, markers, str(file))


# inward normals of the faces (the way a marker on that face must face: into the water)
_FACE_PLANES = (("floor", 2, "floor_z", np.array([0.0, 0.0, -1.0])),
                ("north wall", 0, "x1", np.array([-1.0, 0.0, 0.0])),
                ("south wall", 0, "x0", np.array([1.0, 0.0, 0.0])),
                ("east wall", 1, "y1", np.array([0.0, -1.0, 0.0])),
                ("west wall", 1, "y0", np.array([0.0, 1.0, 0.0])))


def _check_marker_in_pool(file, where: str, m: Marker, pool: PoolBox, tol: float = 1e-3) -> None:
    """A marker must lie inside the pool box (not beyond a wall, below the floor or above the
    surface), and one that lies on a wall or the floor must face into the water (its printed
    face's normal, the marker z axis, pointing into the pool): the camera can never see it
    otherwise, and it would be a typo in rpy_deg."""
    (x0, x1), (y0, y1) = pool.x_range, pool.y_range
    x, y, z = (float(v) for v in m.position)
    key = f"{where}.position_m"
    if not x0 - tol <= x <= x1 + tol:
        raise ConfigError(file, key, m.position.tolist(), f"inside the pool: x in [{x0:g}, {x1:g}] m (pool.x_range_m)")
    if not y0 - tol <= y <= y1 + tol:
        raise ConfigError(file, key, m.position.tolist(), f"inside the pool: y in [{y0:g}, {y1:g}] m (pool.y_range_m)")
    if z > pool.floor_z + tol:
        raise ConfigError(file, key, m.position.tolist(),
                          f"not below the floor: z <= pool.floor_z_m = {pool.floor_z:g} m (z points down)")
    if z < pool.surface_z - tol:
        raise ConfigError(file, key, m.position.tolist(),
                          f"under water: z >= pool.surface_z_m = {pool.surface_z:g} m (z points down)")
    values = {"floor_z": pool.floor_z, "x0": x0, "x1": x1, "y0": y0, "y1": y1}
    n = m.R[:, 2]
    for face, axis, which, inward in _FACE_PLANES:
        if abs(float(m.position[axis]) - values[which]) <= tol:
            if float(n @ inward) < 0.9:        # within ~25 deg of facing straight into the water
                raise ConfigError(file, f"{where}.rpy_deg", [round(float(a), 6) for a in np.degrees(euler_from_R(m.R))],
                                  f"a marker on the {face} facing into the water (its printed face points "
                                  f"{'into the ' + face if float(n @ inward) < -0.9 else 'sideways'}; "
                                  f"e.g. rpy_deg = {[round(float(a), 6) + 0.0 for a in np.degrees(euler_from_R(FACE_ROTATIONS[face.split()[0]]))]})")


def floor_grid(*, dictionary: str = "DICT_4X4_1000", marker_side_m: float = 0.20, spacing_m: float = 0.35,
               x_range_m=(-4.55, 4.55), y_range_m=(-4.55, 4.55), floor_z_m: float = 1.1, pool_margin_m: float = 0.45,
               depth_m: float = 4.0, first_id: int = 0, wall_markers: bool = True) -> dict:
    """A map document (the dict a TOML file would hold) for a regular floor grid.

    Markers are centred on ``x_range_m[0] + k*spacing_m`` (likewise y) up to the range's end, laid
    face up with the code's top toward pool -y; ids count row by row (x fastest).  With
    ``wall_markers`` one row of markers runs along each wall at mid-depth (ids after the floor's).
    """
    if spacing_m < marker_side_m:
        raise ValueError(f"floor_grid: spacing_m ({spacing_m}) must be >= marker_side_m ({marker_side_m})")
    xs = np.arange(x_range_m[0], x_range_m[1] + 1e-9, spacing_m)
    ys = np.arange(y_range_m[0], y_range_m[1] + 1e-9, spacing_m)
    px = (x_range_m[0] - pool_margin_m, x_range_m[1] + pool_margin_m)
    py = (y_range_m[0] - pool_margin_m, y_range_m[1] + pool_margin_m)
    markers = []
    mid = first_id
    for y in ys:
        for x in xs:
            markers.append({"id": mid, "position_m": [round(float(x), 6), round(float(y), 6), floor_z_m],
                            "rpy_deg": [180.0, 0.0, 0.0]})
            mid += 1
    if wall_markers:
        zmid = round(floor_z_m - depth_m / 2.0, 6)
        walls = [("north", [(px[1], float(y), zmid) for y in ys[::2]]),
                 ("south", [(px[0], float(y), zmid) for y in ys[::2]]),
                 ("east", [(float(x), py[1], zmid) for x in xs[::2]]),
                 ("west", [(float(x), py[0], zmid) for x in xs[::2]])]
        for face, pts in walls:
            rpy = [round(float(a), 6) + 0.0 for a in np.degrees(euler_from_R(FACE_ROTATIONS[face]))]
            for p in pts:
                markers.append({"id": mid, "position_m": [round(v, 6) for v in p], "rpy_deg": rpy})
                mid += 1
    return {"map": {"kind": "aruco", "dictionary": dictionary, "marker_side_m": marker_side_m},
            "pool": {"x_range_m": list(px), "y_range_m": list(py), "floor_z_m": floor_z_m,
                     "surface_z_m": round(floor_z_m - depth_m, 6)},
            "marker": markers}


def map_to_toml(doc: dict, header: str = "") -> str:
    """Serialise a map document (as produced by :func:`floor_grid`) to TOML text (numbers to 9
    decimals), after ``header`` as comment lines."""
    def rounded(v):
        if isinstance(v, dict):
            return {k: rounded(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [rounded(x) for x in v]
        if isinstance(v, float):
            return round(v, 9)
        return v

    text = toml_text({k: rounded(doc[k]) for k in ("map", "pool", "marker")})
    return toml_comments(header) + "\n" + text if header else text


def write_map(doc: dict, path: str | Path, header: str = "") -> Path:
    """Validate ``doc`` and write it as a TOML map file."""
    parse_map(doc, path)
    path = Path(path)
    path.write_text(map_to_toml(doc, header))
    return path
