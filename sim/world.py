"""The simulated vehicle (:class:`SimWorld`): the plant (the truth, eq. 13), the scenario's
seeded realisation, and the simulated clock.

The twins that live in it (liva_fsw/sim/twins.py, the camera twin) attach when they open: the
thruster twin supplies the PWM the plant feels, the sensors sample the true state at their own
instants (the physics step is ``physics_dt_s``).

Clocks: with ``clock="fast"`` simulated time only moves when asked (:meth:`SimWorld.advance_to`),
as fast as the CPU allows; with ``clock="realtime"`` simulated time is ``time.monotonic()``
(offset), and the daemon's backend advances the physics to it before every tick (a world thread is
available too, ``start_realtime(threaded=True)``, but on a loaded machine it lags and starves for
the GIL).
"""
from __future__ import annotations

import threading
import time

import numpy as np

from liva_fsw.core.ports import ThrusterOutput


class SimWorld:
    """The simulated vehicle and its clock.  One per simulated backend; the twins that live in
    it get it as their constructor's ``world=`` (liva_fsw/sim/backend.py)."""

    def __init__(self, vehicle, *, seed: int = 1, scenario: str = "tracking", physics_dt: float = 1e-3,
                 clock: str = "fast", mission_duration_s: float = 120.0, reference: str | None = None):
        if clock not in ("fast", "realtime"):
            raise ValueError(f"clock must be 'fast' or 'realtime', got {clock!r}")
        from liva_fsw.core.trajectory import reference as reference_of
        from liva_fsw.sim.plant import Plant
        from liva_fsw.sim.scenarios import load_scenario, realise

        self.scenario = load_scenario(scenario)
        if reference is not None and reference != self.scenario.reference:
            # the mission flies another reference (run --trajectory r1-pool): start at its r(0)
            self.scenario = self.scenario.with_(reference=reference)
        r0 = reference_of(self.scenario.reference).eval(0.0)[0]
        # one seeded realisation of the scenario (current, noise, uncertainty, disturbances,
        # faults), indexed by mission time: the scenario clock starts with the mission
        self.rl = realise(self.scenario, vehicle.params, vehicle.thruster_names, r0, seed=seed,
                          duration_s=mission_duration_s)
        self.vehicle = vehicle
        # the thrusters follow the calibration file's dynamics when the scenario says so
        # ([actuation] thruster_dynamics, e.g. vehicle-tracking); the daemon's drivers bring
        # their own rates and latencies, so of the scenario's [actuation]/[sensors] only this acts
        self.plant = Plant(vehicle, params=self.rl.plant_params, eta0=self.rl.eta0,
                           dynamics=True if self.scenario.thruster_dynamics else None, dt=float(physics_dt))
        self.physics_dt = float(physics_dt)
        self.clock_kind = clock
        self.t = 0.0                      # simulated time of the plant state [s]
        self.steps = 0
        self.lock = threading.RLock()
        self._sensors: list = []
        self._esc = None                  # supplies the PWM the plant feels (``_apply(t)``)
        self._t0_wall = time.monotonic()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.t_scenario0: float | None = None
        self._place_pending = False
        self._scenario_done = False
        self.neutral_pwm = np.full(len(vehicle.thruster_names), vehicle.thrusters.pwm_neutral_us)
        self.noise = np.zeros(6)

    def start_scenario(self, t: float, *, place: bool = False) -> None:
        """The mission starts at simulated time t: from then on the scenario's current,
        disturbances, faults and noise act.  ``place=True`` also puts the vehicle at the
        scenario's initial condition (r(0) + initial error, at rest), as ``liva-fsw sim`` starts."""
        with self.lock:
            self.t_scenario0 = t
            self._scenario_done = False
            self._place_pending = bool(place)
            self._maybe_place()

    def _maybe_place(self) -> None:
        if self._place_pending and self.t_scenario0 is not None and self.t >= self.t_scenario0 - 1e-9:
            self.plant.eta = self.rl.eta0.copy()
            self.plant.nu = np.zeros(6)
            self._place_pending = False
            for s in self._sensors:          # what they measured at this instant was before the move
                s._resample(self.t, self)

    def stop_scenario(self, t: float) -> None:
        with self.lock:
            self._scenario_done = True

    def _environment(self, t: float) -> None:
        p, rl = self.plant, self.rl
        if self.t_scenario0 is None:
            p.current_ned = np.zeros(3)
            p.f_ext_ned = np.zeros(3)
            return
        k = int(round((t - self.t_scenario0) / rl.dt))
        k = min(max(k, 0), rl.n - 1)
        p.current_ned = rl.current_ned[k]
        p.f_ext_ned = rl.f_ext_ned[k]
        tm = t - self.t_scenario0
        p.capacity = np.where(tm >= rl.fault_t, rl.fault_cap, 1.0)
        self.noise = rl.noise[k]

    # -- the clock -----------------------------------------------------------------------
    def now(self) -> float:
        if self.clock_kind == "fast":
            return self.t
        return time.monotonic() - self._t0_wall

    def attach(self, driver) -> None:
        """A twin opens: a thruster output becomes the plant's actuator (``_apply(t)`` at every
        physics step), any other twin a sensor (``_sample_now(t, world)`` at every step)."""
        with self.lock:
            if isinstance(driver, ThrusterOutput):
                self._esc = driver
            else:
                self._sensors.append(driver)
            driver._sample_now(self.t, self)

    def set_actuator(self, actuator) -> None:
        """Let something other than a thruster twin supply the PWM the plant feels: an
        object with ``_apply(t) -> pwm | None`` called at every physics step (``liva-fsw sitl``:
        what the simulated ArduSub board outputs, when it outputs it)."""
        with self.lock:
            self._esc = actuator

    def advance_to(self, t: float) -> None:
        """Integrate the truth up to simulated time t in physics steps; sensors sample on the way.

        Each step applies the PWM the simulated board outputs at the step's start (neutral while
        it outputs nothing), as ``liva_fsw.sim.runner`` does."""
        with self.lock:
            dt = self.physics_dt
            while self.t + dt <= t + 1e-12:
                pwm = self.neutral_pwm
                if self._esc is not None:
                    out = self._esc._apply(self.t)
                    if out is not None:
                        pwm = out
                self._environment(self.t)
                self.plant.step(dt, pwm)
                self.t += dt
                self.steps += 1
                if self._place_pending:
                    self._maybe_place()
                for s in self._sensors:
                    s._sample_now(self.t, self)

    # -- real-time world thread ----------------------------------------------------------
    def start_realtime(self, *, threaded: bool = False) -> None:
        """Start stepping the physics with the monotonic clock.  The daemon then calls
        ``advance_to(now)`` every tick; ``threaded=True`` instead runs a world thread (for users
        of the drivers alone).

        The clock never steps back: a realtime world's clock has run since it was built, and the
        drivers that opened meanwhile (seconds, for a real MAVLink board) already hold times of
        it.  Re-anchoring it to the physics state (t = 0) stepped it back by the open time and
        left the MAVLink driver's next send slot seconds in the future.  The physics state
        starts at the clock instead: the vehicle is where it was when the world was built (no
        thrust, no scenario acted yet).  It is not integrated over the open time: seconds of
        physics at once on the loop's thread would stall every driver thread (the GIL) just as
        the drivers start judging their links.  A clock behind the physics (advanced by hand)
        jumps forward to it."""
        if self.clock_kind != "realtime" or self._thread is not None:
            return
        with self.lock:
            now = self.now()
            if self.t > now:
                self._t0_wall = time.monotonic() - self.t    # forward, never back
            else:
                self.t = now
        if threaded:
            self._thread = threading.Thread(target=self._run, name="simworld", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        period = max(self.physics_dt, 0.001)
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.advance_to(self.now())
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                nxt = time.monotonic()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
