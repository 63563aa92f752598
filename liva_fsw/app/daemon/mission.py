"""Mission references: the (3, 6) reference [r, r_dot, r_ddot] the controller follows in each
state, and the validation of a ``start`` request into a mission.

* a mission: the paper's r1 / r2 (liva_fsw.core.trajectory), a hold where the vehicle is, or a
  waypoint route (liva_fsw.core.waypoints), evaluated at mission time t - t0;
* armed, after a mission and in abort ``hold``: a hold at a point (level: phi = theta = 0);
* abort ``surface``: the held point rising at :data:`SURFACE_RATE_M_S`.
"""
from __future__ import annotations

import numpy as np

from liva_fsw.app.daemon.commands import CommandError, _v_start
from liva_fsw.core.constants import REFERENCES

SURFACE_RATE_M_S = 0.1          # abort "surface": the reference rises at this rate (z is down)


class ConstRef:
    """A constant reference (hold): ``eval(t)`` is always ``r``."""

    def __init__(self, r):
        self.r = r

    def eval(self, t):
        return self.r


def hold_at(eta: np.ndarray) -> np.ndarray:
    """Hold at eta's position and heading, level (phi = theta = 0), at rest."""
    r = np.zeros((3, 6))
    r[0] = eta
    r[0, 3] = 0.0
    r[0, 4] = 0.0
    return r


def hold_at_ref(r: np.ndarray) -> np.ndarray:
    """Hold at a reference's point (its pose, at rest): where a mission ends."""
    h = np.zeros((3, 6))
    h[0] = r[0]
    return h


def surfacing(t0: float, r: np.ndarray, now: float, rate: float = SURFACE_RATE_M_S) -> np.ndarray:
    """The hold ``r`` taken at ``t0``, rising (z decreasing) at ``rate`` since."""
    out = r.copy()
    out[0, 2] = r[0, 2] - rate * (now - t0)
    out[1, 2] = -rate
    return out


def check_route(wps: np.ndarray, pool, depth_limit_m: float, margin_m: float):
    """The first waypoint the vehicle must not be sent to, as (where, value, why), or None.

    ``wps``: (n, 4) rows x, y, z [m], psi [rad]; ``pool``: ((x0, x1), (y0, y1), surface_z,
    floor_z) from the pool map file, or None; a waypoint must keep ``margin_m`` from the walls,
    the floor and the surface, and must not be deeper than the depth limit (the depth_limit
    failsafe's threshold, z down)."""
    for i, (x, y, z, _psi) in enumerate(np.asarray(wps, dtype=float)):
        row = [float(x), float(y), float(z)]
        if z > depth_limit_m:
            return (f"[{i}][2]", row[2], f"a depth within the depth limit ({depth_limit_m:g} m, "
                                         "failsafe.depth_limit.threshold_m)")
        if pool is None:
            continue
        (x0, x1), (y0, y1), zs, zf = pool
        m = margin_m
        for j, (v, lo, hi, what) in enumerate(((x, x0, x1, "x"), (y, y0, y1, "y"), (z, zs, zf, "z"))):
            if not lo + m <= v <= hi - m:
                return (f"[{i}][{j}]", row[j], f"a {what} inside the pool, {m:g} m from its "
                                               f"{'surface and floor' if what == 'z' else 'walls'}: "
                                               f"[{lo + m:g}, {hi - m:g}] m (the pool map's [pool] box)")
    return None


def build_mission(req: dict, m, eta: np.ndarray, duration: float, depth_limit_m: float = float("inf")):
    """Validate a start request against the mission config ``m`` and build its reference from
    the current pose ``eta``: returns (kind, ref_obj, duration).  ``duration``: the default.
    ``req`` may be raw (it is validated here) or already validated (waypoints as an array)."""
    from liva_fsw.core.trajectory import reference
    from liva_fsw.core.waypoints import WaypointReference
    if not isinstance(req.get("waypoints"), np.ndarray):
        req = _v_start(req)
    kind = req.get("trajectory", m.trajectory)
    if "duration_s" in req:
        duration = req["duration_s"]
    if kind in REFERENCES:
        ref = reference(kind)
    elif kind == "hold":
        ref = ConstRef(hold_at(eta))
    else:
        wps = req.get("waypoints", m.waypoints)
        if wps is None:
            raise CommandError("start: trajectory 'waypoints' needs waypoints (in the request or the config)")
        bad = check_route(wps, m.pool, depth_limit_m, m.wall_margin_m)
        if bad is not None:
            where, value, why = bad
            raise CommandError(f"start: waypoints{where} = {value!r}: {why}")
        vmax = req.get("max_speed_m_s", m.max_speed_m_s)
        ref = WaypointReference(eta, wps, max_speed_m_s=vmax, max_yaw_rate_rad_s=m.max_yaw_rate_rad_s,
                                dwell_s=m.dwell_s)
        if "duration_s" not in req:
            duration = ref.duration
    return kind, ref, duration


def mission_done(kind: str, ref, duration: float, out, accept_radius_m: float) -> bool:
    """r1/r2/hold end with their duration; a waypoint mission also needs the vehicle within
    ``accept_radius_m`` of its last waypoint (else the mission_timeout failsafe)."""
    if kind != "waypoints":
        return True
    if not out.ok:
        return False
    final = ref.eval(duration)[0]
    return float(np.linalg.norm(out.eta_hat[:3] - final[:3])) <= accept_radius_m
