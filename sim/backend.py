"""The simulated backend: the daemon flies the simulated vehicle (:class:`SimWorld`) through the
same hooks as the vehicle (:class:`liva_fsw.core.ports.Backend`).

Built from the daemon config (its ``[sim]`` values and driver names) by whoever starts the daemon
(``liva-fsw run --sim``, the SITL runner, the loop benchmark)::

    backend = SimBackend(cfg)
    Daemon(cfg, backend=backend)

When the daemon tells it the vehicle (``setup``), it builds the world if a configured driver lives
in it (a class with ``needs_world = True``: the twins of liva_fsw/sim/twins.py, the camera twin),
and gives those drivers the world (``world=``); the others (a real MAVLink or VN-100 driver in
SITL) get its clock only.  Without such a driver it is the vehicle's backend (monotonic time).

Clocks: ``[sim] clock = "fast"``: simulated time moves only when the daemon's stepped clock calls
:meth:`advance_to`; ``"realtime"``: simulated time is the monotonic clock (offset) and the daemon
calls :meth:`catch_up` before each tick, which steps the physics to it.
"""
from __future__ import annotations

import numpy as np

from liva_fsw.core import registry
from liva_fsw.core.config import ConfigError
from liva_fsw.core.ports import Backend, Driver, DriverError
from liva_fsw.sim.world import SimWorld


class SimBackend(Backend):
    """The simulated vehicle as the daemon's backend.  ``cfg``: the daemon config (a
    :class:`~liva_fsw.app.daemon.config.DaemonConfig` with a ``[sim]`` section)."""

    def __init__(self, cfg):
        if cfg.sim is None:
            raise ConfigError(cfg.file, "sim", None, "a [sim] section (the simulated backend flies it)")
        self.cfg = cfg
        self.sim = cfg.sim
        self.world: SimWorld | None = None
        self.clock_kind = "realtime"

    def setup(self, vehicle, *, mission_duration_s: float) -> None:
        specs = (("attitude", self.cfg.attitude), ("position", self.cfg.position), ("thrusters", self.cfg.thrusters))
        if not any(getattr(registry.load(role, spec.name), "needs_world", False) for role, spec in specs):
            return                                   # nothing lives in a world: monotonic time
        s = self.sim
        from liva_fsw.core.constants import REFERENCES
        traj = self.cfg.mission.trajectory
        self.world = SimWorld(vehicle, seed=s.seed, scenario=s.scenario, physics_dt=s.physics_dt_s,
                              clock=s.clock, mission_duration_s=mission_duration_s,
                              reference=traj if traj in REFERENCES else None)
        self.clock_kind = s.clock

    def now(self) -> float:
        w = self.world
        return super().now() if w is None else w.now()

    def make_driver(self, role: str, name: str, options: dict) -> Driver:
        cls = registry.load(role, name)
        if getattr(cls, "needs_world", False):
            if self.world is None:
                raise DriverError(f"{role} driver {name!r}: the simulated backend was not set up (setup())")
            return cls(dict(options), clock=self.now, world=self.world)
        return cls(dict(options), clock=self.now)

    def advance_to(self, t: float) -> None:
        if self.clock_kind != "fast":
            super().advance_to(t)
        self.world.advance_to(t)

    def start(self) -> None:
        if self.world is not None and self.clock_kind == "realtime":
            self.world.start_realtime()

    def catch_up(self, t: float) -> None:
        if self.world is not None and self.clock_kind == "realtime":
            self.world.advance_to(t)

    def mission_started(self, t: float, *, place: bool = False) -> None:
        if self.world is not None:
            self.world.start_scenario(t, place=place)

    def mission_ended(self, t: float) -> None:
        if self.world is not None:
            self.world.stop_scenario(t)

    def true_eta(self) -> np.ndarray | None:
        return None if self.world is None else self.world.plant.eta.copy()

    def metadata(self) -> dict:
        return {"scenario": self.sim.scenario, "seed": self.sim.seed}

    def thrusters_have_dynamics(self) -> bool:
        """The simulated thrusters lag only in a scenario that gives them dynamics
        (``[actuation] thruster_dynamics``, e.g. vehicle-tracking)."""
        if self.world is not None:
            return bool(self.world.scenario.thruster_dynamics)
        from liva_fsw.sim.scenarios import load_scenario
        return bool(load_scenario(self.sim.scenario).thruster_dynamics)

    def close(self) -> None:
        if self.world is not None:
            self.world.stop()
