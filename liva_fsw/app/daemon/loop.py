"""The flight daemon: a fixed-rate control loop on asyncio around the flight pipeline.

Loop (DESIGN.md "asyncio loops"):

* ticks are scheduled against absolute deadlines ``t0 + k / rate`` on the daemon's clock, so the
  rate does not drift; the *measured* dt goes to the controller;
* lateness and compute time are measured every tick; a tick whose compute exceeds the period is an
  overrun; deadlines already missed are skipped (counted), never burst through;
* the loop runs on a ``SelectSelector`` event loop: ``select()`` takes a microsecond timeout where
  ``epoll`` rounds up to whole milliseconds, which at 1 kHz would make every sleep late by up to a
  period;
* PWM goes to the output driver at its own rate (``esc_rate_hz``), never faster;
* blocking work (driver open/close, zenoh, log writes) never runs on the loop's thread: drivers own
  their I/O threads, the flight log and the telemetry have writer threads, start-up and shut-down
  I/O goes through ``run_in_executor``;
* ``gc.freeze()`` after start-up, so the collector does not walk the start-up objects mid-flight.

Each tick: the newest sample of every sensor with its stamp (new ones pushed into the estimator),
estimate eta and its derivatives, run the controller, allocate, map to PWM (``ControlPipeline``),
failsafes on a snapshot, PWM to the output driver when its slot is due; the tick goes to the log,
and a decimated snapshot to telemetry.

Every way out (mission end with ``exit_when_done``, SIGTERM, SIGINT, an exception in any task)
goes through :meth:`Daemon._shutdown`: neutral PWM, repeated until the board reports neutral (or a
timeout, which makes the exit status 3), ``STOPPING=1``, log closed, drivers closed.

The daemon flies the backend it is given (:class:`liva_fsw.core.ports.Backend`: the vehicle by
default, the simulated one from ``liva-fsw run --sim``, the SITL runner or a benchmark): the
backend makes the drivers and keeps the time; the daemon's clock (clock.py) awaits on it.  The
parts: clock.py, stats.py (timing), commands.py (operator commands), mission.py (references),
output.py (PWM out, applied command, output verification), snapshot.py (status, telemetry),
state.py, failsafe.py, config.py, sdnotify.py.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import copy
import gc
import math
import os
import queue
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liva_fsw.app.daemon import commands, mission, snapshot
from liva_fsw.app.daemon.clock import (CpuLatencyRequest, OthersOff, check_clock, clock_for, new_event_loop,
                                       realtime_setup)
from liva_fsw.app.daemon.commands import CommandError, CommandIntake
from liva_fsw.app.daemon.config import DaemonConfig
from liva_fsw.app.daemon.gate import DeadlineGate
from liva_fsw.app.daemon.failsafe import FailsafeMonitor, TickSnapshot, stronger
from liva_fsw.app.daemon.output import LINK_CHECK_PERIOD_S, Output
from liva_fsw.app.daemon.sdnotify import Notifier, watchdog_interval
from liva_fsw.app.daemon.state import Mode, StateMachine, TransitionError
from liva_fsw.app.daemon.stats import LoopStats
from liva_fsw.core.ports import Backend

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_CONFIG = 2
EXIT_NOT_NEUTRAL = 3


_FLYING = (Mode.MISSION, Mode.ARMED, Mode.ABORT)
_BOOT, _ARMED, _MISSION, _ABORT = Mode.BOOT, Mode.ARMED, Mode.MISSION, Mode.ABORT


@dataclass
class _LoopState:
    t_next: float                  # the next absolute deadline
    last: float                    # the last tick's time (measured dt)
    last_start: float | None = None


_F64 = np.dtype(np.float64)


def _ref66(r) -> np.ndarray:
    """The reference as the kernels take it: a C-contiguous float64 (3, 6) array."""
    if type(r) is np.ndarray and r.dtype == _F64 and r.shape == (3, 6) and r.flags.c_contiguous:
        return r
    a = np.ascontiguousarray(r, dtype=np.float64)
    if a.shape != (3, 6):
        raise ValueError(f"reference must be (3, 6) [r; r_dot; r_ddot], got {a.shape}")
    return a


def _sample3(v) -> np.ndarray | None:
    """A sensor's 3-vector as the kernels take it (a C-contiguous float64 (3,) array, no copy when
    it is one), or None when any of its numbers is not finite (it must not reach the estimator)."""
    if not (type(v) is np.ndarray and v.dtype == _F64 and v.shape == (3,) and v.flags.c_contiguous):
        v = np.ascontiguousarray(v, dtype=np.float64).reshape(3)
    a, b, c = v.tolist()
    if math.isfinite(a) and math.isfinite(b) and math.isfinite(c):
        return v
    return None


class Daemon:
    """One flight daemon on one backend.  ``backend``: what it flies (default: the vehicle,
    :class:`~liva_fsw.core.ports.Backend`); ``duration_s`` overrides ``mission.duration_s``."""

    def __init__(self, cfg: DaemonConfig, *, backend: Backend | None = None,
                 log_path: str | Path | None = None, notifier: Notifier | None = None,
                 record_timing: bool = False, duration_s: float | None = None, quiet: bool = False):
        from liva_fsw.core.controllers import load_gains
        from liva_fsw.core.pipeline import R_ETA_HAT, ControlPipeline
        from liva_fsw.core.vehicle import load_vehicle

        self.cfg = cfg
        self.quiet = quiet
        self.vehicle = load_vehicle(cfg.vehicle_file)
        self.backend = backend if backend is not None else Backend()
        # thrusters that lag their command (real ones; a simulated vehicle scenario's): F_hat
        # carries their dynamics, and the shipped gains are the set tuned through that path
        tm = cfg.thrust_model
        self.thrust_lag = tm == "calibration" or (tm == "auto" and self.backend.thrusters_have_dynamics())
        self.gains = load_gains(cfg.controller, cfg.gains_file, scenario="vehicle" if self.thrust_lag else "tracking")
        self.flying_gains = copy.deepcopy(self.gains)   # set_gains moves within a factor of these
        self.pipe = ControlPipeline(self.vehicle, self.gains, cfg.controller, cfg.dt)
        # dt cap: a late tick integrates at most this much (the observer's explicit Euler step and
        # the integrals stay in their stable range whatever the stall)
        self.pipe.max_dt = max(cfg.dt, min(10.0 * cfg.dt, 0.05))
        self.intake = CommandIntake(cfg.telemetry.commands, prepare=self._prepare_command)
        self.period = cfg.dt
        self.esc_period = 1.0 / cfg.esc_rate_hz
        self.notifier = notifier if notifier is not None else Notifier()
        self.sm = StateMachine()
        self.failsafes = FailsafeMonitor.from_configs(cfg.failsafes)
        self._snap = TickSnapshot(t=0.0, mode="boot", imu_age_s=math.inf, pos_age_s=math.inf, link_ok=True)
        self._eta_true = None                   # the backend's truth at the last tick (tick -> log)
        # the other Python threads (log, telemetry) keep off the GIL across the deadlines (gate.py)
        self.gate = DeadlineGate(guard_s=cfg.gil_gate_us * 1e-6) if cfg.gil_gate_us > 0 else None
        self._row_eta_hat = R_ETA_HAT           # TickOutput.rows' eta_hat row
        self.stats = LoopStats(self.period, record=record_timing)
        self.mission_duration = duration_s if duration_s is not None else cfg.mission.duration_s
        check_clock(cfg)            # a fast simulated clock cannot drive a real device: refused here
        self.backend.setup(self.vehicle, mission_duration_s=self.mission_duration)
        if self.thrust_lag:
            self.pipe.set_thrust_model(self.vehicle.thrusters.dynamics, cfg.thrust_model_latency_s)
        self.clock = clock_for(self.backend, spin_s=cfg.spin_us * 1e-6)
        self.attitude = self.backend.make_driver("attitude", cfg.attitude.name, cfg.attitude.options)
        self.position = self.backend.make_driver("position", cfg.position.name, cfg.position.options)
        self.thrusters = self.backend.make_driver("thrusters", cfg.thrusters.name, cfg.thrusters.options)
        if self.gate is not None:                # their worker threads keep clear of the deadlines too
            for drv in (self.attitude, self.position, self.thrusters):
                drv.set_deadline_gate(self.gate)
        self.out = Output(self.thrusters, self.pipe, None, self.esc_period)   # the pipeline's calibration table
        self.pipe.warm_up()                     # compiled kernels loaded now, not in the first tick
        self.neutral = self.out.neutral
        self.log_path = Path(log_path) if log_path else None
        self.log = None                          # the recorder (log and live view), liva_fsw/app/log/recorder.py
        self.live_url: str | None = None
        self.log_health_note = ""                # the log's last failure, shown in status and telemetry
        self.final_log_health: dict | None = None  # the log's health once it is closed
        self.metrics_list: list = []             # MissionMetrics of every mission flown (flight_metrics.py)
        self.mission_metrics = None              # the current mission's, accumulated tick by tick
        self._last_metrics_push = -math.inf
        self.telemetry = None
        self.stop_reason: str | None = None
        self.exit_code = EXIT_OK
        self._stop_event: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        # per-tick state
        self.action: str | None = None          # failsafe / abort action in force
        self.ref_obj = None                     # mission reference (t relative to mission start)
        self.hold_ref = None                    # (3, 6) for armed hold / abort hold / surface
        self.surface_from: tuple[float, np.ndarray] | None = None
        self.t_mission0: float | None = None
        self.t_mission_now = -1.0               # mission time of the last tick (-1: no mission)
        self.mission_kind = cfg.mission.trajectory
        self.mission_limit = math.inf           # the mission_timeout failsafe's limit [s]
        self.mission_duration_active: float | None = None
        self.last_out = None
        self.last_pwm = self.neutral.copy()
        self.last_ref = np.zeros((3, 6))
        self.eta_meas = np.full(6, np.nan)
        self._att_t = -math.inf
        self._pos_t = -math.inf
        self._t_next: float | None = None
        self.events: list[dict] = []
        self.missions_completed = 0
        self.mission_status = ""
        self._watchdog_period = watchdog_interval()
        self._last_wd = -math.inf
        self._last_status = -math.inf
        self._last_tm = -math.inf
        self._tm_period = 1.0 / cfg.telemetry.rate_hz
        self._stale_pos_s = cfg.failsafes["stale_position"].threshold
        self._stale_imu_s = cfg.failsafes["stale_imu"].threshold
        fs_stall = cfg.failsafes.get("loop_stall")
        self._stall_threshold = fs_stall.threshold if fs_stall is not None else 0.5
        self._fail_grace = max(self.gains.window_position_s, self.gains.window_attitude_s) + 10 * self.period + 0.05
        self._auto = None                        # auto arm/start (`liva-fsw run --sim`): (stage, t)
        self._catch_up = False                   # a real-time clock: the backend catches up each tick
        self.ready = False
        self.neutral_confirmed = False
        self.physics_s = 0.0                     # time spent catching the simulated world up (realtime)
        # the control thread (see "main loop"): its stop flag, the calls it runs between ticks
        self._ctl_thread: threading.Thread | None = None
        self._ctl_task: asyncio.Task | None = None
        self._ctl_stop = threading.Event()
        self._ctl_error: BaseException | None = None
        self._ctl_calls: queue.SimpleQueue = queue.SimpleQueue()
        self._ctl_lock = threading.Lock()
        self._ctl_open = False                   # the control thread takes calls (ticking)
        self.realtime_notes: list[str] = []      # what realtime_setup could and could not do
        self.realtime_notes_process: list[str] = []   # ... for the daemon's other threads
        self.cpu_latency_note = ""                # what the PM QoS CPU latency request got (clock.py)
        self._others_off: OthersOff | None = None   # the other threads kept off the control CPUs
        self._cpu_latency: CpuLatencyRequest | None = None
        self.stalls = 0                          # ticks that came a loop_stall threshold late
        self.reinits = 0                         # estimator + observer re-initialisations
        self._fail_since: float | None = None    # the pipeline has failed since (sensors fresh)
        self._last_reinit = -math.inf
        self._last_refusal_note = -math.inf
        self._loop_gap = 0.0

    def say(self, msg: str, *, force: bool = False) -> None:
        """A progress line on stderr (``quiet`` hides them, never an error: ``force``)."""
        if force or not self.quiet:
            print(f"[liva-fsw] {msg}", file=sys.stderr, flush=True)

    NOTE_MAX_CHARS = 400

    def note(self, message: str, *, level: str = "info", kind: str = "note", **extra) -> None:
        t = self.clock.now()
        if len(message) > self.NOTE_MAX_CHARS:       # never a huge line in the events, log or tm/event
            message = message[:self.NOTE_MAX_CHARS] + f"... ({len(message)} characters)"
        ev = {"t": t, "kind": kind, "level": level, "message": message, "mode": self.sm.mode.value, **extra}
        self.events.append(ev)
        if len(self.events) > 1000:
            del self.events[:500]
        if self.log is not None:
            self.log.event(t, message, level=level, name=kind)
        if self.telemetry is not None:
            self.telemetry.event(ev)
        if level in ("warning", "error", "fatal") or kind in ("transition", "failsafe", "command", "shutdown"):
            self.say(message, force=level in ("error", "fatal"))

    # -- health ----------------------------------------------------------------------------
    def health(self, now: float) -> tuple[bool, str]:
        att = self.attitude.latest()
        pos = self.position.latest()
        fs = self.cfg.failsafes
        probs = []
        if att is None or now - att.t > fs["stale_imu"].threshold or not np.all(np.isfinite(att.euler)):
            probs.append("IMU " + ("silent" if att is None else "stale or bad"))
        if pos is None or now - pos.t > fs["stale_position"].threshold or not np.all(np.isfinite(pos.xyz)):
            probs.append("position " + ("none" if pos is None else "stale or bad"))
        if not self.out.link_ok:
            probs.append("thruster link: " + (self.out.link_detail or "down"))
        if self.last_out is not None and not self.last_out.ok:
            probs.append("estimator not ready")
        return (not probs), "; ".join(probs)

    # -- references ------------------------------------------------------------------------
    def _current_eta(self) -> np.ndarray:
        if self.last_out is not None and self.last_out.ok and np.all(np.isfinite(self.last_out.eta_hat)):
            return self.last_out.eta_hat.copy()
        if np.all(np.isfinite(self.eta_meas)):
            return self.eta_meas.copy()
        return np.zeros(6)

    def _hold_here(self) -> np.ndarray:
        return mission.hold_at(self._current_eta())

    def reference_at(self, now: float) -> np.ndarray:
        mode = self.sm.mode
        if mode == Mode.MISSION and self.ref_obj is not None:
            return self.ref_obj.eval(now - self.t_mission0)
        if mode == Mode.ABORT and self.action == "surface" and self.surface_from is not None:
            return mission.surfacing(*self.surface_from, now)
        if self.hold_ref is not None:
            return self.hold_ref
        return self._hold_here()

    def build_mission(self, req: dict):
        """Validate a start request and build its reference: returns (kind, ref_obj, duration)."""
        fs = self.cfg.failsafes["depth_limit"]
        return mission.build_mission(req, self.cfg.mission, self._current_eta(), self.mission_duration,
                                     fs.threshold if fs.enabled else math.inf)

    def _prepare_command(self, name: str, req: dict) -> dict:
        """Off the loop (zenoh's thread): build a start's reference from the current pose, so the
        loop only checks the state and switches to it."""
        if name == "start":
            return {**req, commands.BUILT: self.build_mission(req)}
        return req

    # -- commands (run on the control thread, between ticks) ----------------------------------
    async def command(self, name: str, req: dict) -> dict:
        """Validate and run one command between two ticks (on the control thread while it ticks,
        here otherwise): the in-process way, for tests and tools; raises if refused (nothing
        changed then).  Commands over zenoh go through the intake (:meth:`_apply_commands`)."""
        fut = self.between_ticks(lambda: self._run_command(name, req, validated=False))
        if fut is None:
            return self._run_command(name, req, validated=False)
        return await asyncio.wrap_future(fut)

    def _run_command(self, name: str, req: dict, *, validated: bool) -> dict:
        try:
            now = self.clock.now()
            reply = commands.apply(self, now, name, req) if validated else commands.handle(self, now, name, req)
        except (CommandError, TransitionError, ValueError) as exc:
            self.note(f"command {name} refused: {exc}", level="warning", kind="command")
            raise
        if name != "status":
            self.note(f"command {name} accepted", kind="command")
        return reply

    def _command(self, name: str, req: dict) -> dict:
        return commands.handle(self, self.clock.now(), name, req)

    def between_ticks(self, fn) -> concurrent.futures.Future | None:
        """Hand ``fn()`` to the control thread, which runs it between two ticks
        (:meth:`_drain_calls`); any thread may call this.  Returns the future of its result, or
        None when the control thread is not ticking (then the caller runs ``fn`` itself, on the
        event loop: start-up and shut-down)."""
        with self._ctl_lock:
            if not self._ctl_open:
                return None
            fut: concurrent.futures.Future = concurrent.futures.Future()
            self._ctl_calls.put((fut, fn))
            return fut

    def _drain_calls(self) -> None:
        """The one place where the control thread runs what other threads handed it (operator
        commands): between ticks, in order, each to completion."""
        calls = self._ctl_calls
        if calls.empty():                         # nearly every tick: no exception raised and caught
            return
        while True:
            try:
                fut, fn = calls.get_nowait()
            except queue.Empty:
                return
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(fn())
                except BaseException as exc:       # the caller gets the error; the loop goes on
                    fut.set_exception(exc)

    def _close_calls(self) -> None:
        """The control thread stops taking calls; what is still queued is refused."""
        with self._ctl_lock:
            self._ctl_open = False
        while True:
            try:
                fut, _fn = self._ctl_calls.get_nowait()
            except queue.Empty:
                return
            if fut.set_running_or_notify_cancel():
                fut.set_exception(CommandError("the control loop has stopped"))

    COMMANDS_PER_TICK = 4

    def _apply_commands(self, now: float) -> None:
        """Between ticks: a few validated requests from the intake, oldest first; then, at most
        once a second, one note for the commands refused before they reached the loop."""
        for r in self.intake.take(self.COMMANDS_PER_TICK):
            try:
                reply = self._run_command(r.name, r.req, validated=True)
            except Exception as exc:
                if not r.future.done():
                    r.future.set_exception(exc)
            else:
                self.intake.stats.applied += 1
                if not r.future.done():
                    r.future.set_result(reply)
        if now - self._last_refusal_note >= 1.0:
            self._last_refusal_note = now
            new, last = self.intake.new_refusals()
            if new:
                n = sum(new.values())
                kinds = ", ".join(f"{v} {k}" for k, v in sorted(new.items()))
                self.note(f"{n} command(s) refused before the loop ({kinds}); last: {last}", level="warning",
                          kind="command")

    def status(self, now: float) -> dict:
        return snapshot.status(self, now)

    # -- state changes -----------------------------------------------------------------------
    def _transition(self, event: str, reason: str, **kw) -> None:
        now = self.clock.now()
        tr = self.sm.fire(event, now, reason, **kw)
        self.note(f"state {tr.src.value} -> {tr.dst.value} ({reason})", kind="transition",
                  src=tr.src.value, dst=tr.dst.value, event=event)

    def reinit_estimation(self, now: float, reason: str) -> None:
        """A fault (a stall, a pipeline that keeps failing): start the estimator, the observer and
        the controller states afresh from the newest samples (pushed again at the next tick)."""
        self.pipe.reset()
        self._att_t = -math.inf
        self._pos_t = -math.inf
        self._fail_since = None
        self._last_reinit = now
        self.reinits += 1
        self.note(f"estimator and observer re-initialised from the newest samples ({reason})",
                  level="warning", kind="estimator")

    def _soft_reset(self) -> None:
        """Clear controller and observer states (not the estimator's samples) before thrust."""
        self.pipe.reset_controller()

    def _start_mission(self, now, kind, ref, duration, healthy, why) -> None:
        self._transition("start", f"mission {kind} for {duration:g} s", healthy=healthy, health_reason=why)
        self.ref_obj = ref
        self.mission_kind = kind
        # the mission's t = 0 is the next tick; a cold start (the paper's simulations start with
        # empty controller, observer and estimator states) resets the pipeline for it
        t_next = self._t_next
        self.t_mission0 = t_next if (t_next is not None and t_next >= now - 1e-9) else now + self.period
        if self.cfg.mission.cold_start:
            self.pipe.reset()
            self._att_t = -math.inf        # re-push the newest samples into the fresh estimator
            self._pos_t = -math.inf
        self.mission_limit = duration + self.cfg.mission.timeout_margin_s
        self.mission_duration_active = duration
        self.mission_status = "running"
        from liva_fsw.app.daemon.flight_metrics import MissionMetrics
        if self.mission_metrics is not None and not self.mission_metrics.final:
            self.mission_metrics.end(False)
        self.mission_metrics = MissionMetrics(len(self.metrics_list) + 1, self.vehicle.allocator.K_T,
                                              self.cfg.control_rate_hz, truth=self.backend.true_eta() is not None)
        self.metrics_list.append(self.mission_metrics)
        self._last_metrics_push = -math.inf
        if self.log is not None:
            self.log.mission(self.t_mission0, ref, duration)
        self.backend.mission_started(self.t_mission0,
                                     place=self.cfg.sim.place_at_start if self.cfg.sim is not None else False)

    def _enter_abort(self, now: float, action: str, reason: str) -> None:
        if self.sm.mode != Mode.ABORT:
            self._transition("abort", reason)
        new = stronger(self.action, action)
        if new != self.action:
            self.action = new
            eta = self._current_eta()
            self.hold_ref = mission.hold_at(eta)
            self.surface_from = (now, mission.hold_at(eta))
            self._soft_reset()
            self.note(f"abort action: {new} ({reason})", level="warning", kind="failsafe", action=new)
            if new == "neutral":
                self._to_neutral_now()
        if self.t_mission0 is not None and self.mission_status == "running":
            self.mission_status = "aborted"

    def _to_neutral_now(self) -> None:
        self.last_pwm = self.neutral.copy()
        self.out.send(self.clock.now(), self.neutral)

    # -- the tick ----------------------------------------------------------------------------
    def tick(self, now: float, dt: float) -> None:
        finite_ok = True
        detail = ""
        att = self.attitude.latest()
        pos = self.position.latest()
        imu_age = now - att.t if att is not None else math.inf
        pos_age = now - pos.t if pos is not None else math.inf
        # new samples, pushed with their stamps in the pipeline's step (NaN: nothing to push)
        att_t = pos_t = hold_t = math.nan
        att_y = pos_y = hold_y = None
        if att is not None and att.t != self._att_t:
            self._att_t = att.t
            y = _sample3(att.euler)
            if y is not None:
                att_t, att_y = att.t, y
                self.eta_meas[3:] = y
            else:
                finite_ok, detail = False, "IMU sample"
        if pos is not None and pos.t != self._pos_t:
            self._pos_t = pos.t
            y = _sample3(pos.xyz)
            if y is not None:
                pos_t, pos_y = pos.t, y
                self.eta_meas[:3] = y
            else:
                finite_ok, detail = False, "position fix"
        mode = self.sm.mode
        abort = mode is _ABORT
        action = self.action if abort else None
        holding_action = action == "hold" or action == "surface"
        # "hold with the sensors left": no position -> keep the estimator alive at the held
        # position and take the position axes out of the wrench (attitude-only hold)
        pos_stale = pos_age > self._stale_pos_s
        imu_stale = imu_age > self._stale_imu_s
        if holding_action and pos_stale and self.hold_ref is not None:
            hold_t, hold_y = now, np.ascontiguousarray(self.hold_ref[0, :3], dtype=float)
        if mode is _MISSION and self.ref_obj is not None:      # reference_at(now), its common case inline
            ref = _ref66(self.ref_obj.eval(now - self.t_mission0))
        else:
            ref = _ref66(self.reference_at(now))
        # one compiled call: the pushes, then the tick; what went out is recorded by self.out
        out = self.pipe.step(now, dt, ref, att_t, att_y, pos_t, pos_y, hold_t, hold_y, hold=True)
        ok = out.ok
        # (not while the estimator refills its window after a re-initialisation: no samples yet is
        # not a non-finite number)
        if not ok and mode is not _BOOT and self.stats.ticks > 50 and now - self._last_reinit > self._fail_grace:
            finite_ok, detail = False, detail or "pipeline (estimate/control/allocation)"
        # a pipeline that keeps failing on fresh samples (a state gone non-finite) starts afresh
        if ok or imu_stale or pos_stale:
            self._fail_since = None
        elif self._fail_since is None:
            self._fail_since = now
        elif now - self._fail_since > self._fail_grace and now - self._last_reinit > self._fail_grace:
            self.reinit_estimation(now, f"the pipeline failed for {now - self._fail_since:.2f} s on fresh samples")
        self.last_out = out
        self.last_ref = ref
        # decide the PWM
        live = mode is _ARMED or mode is _MISSION or (abort and holding_action)
        pwm = self.neutral
        if live and ok:
            if holding_action and (imu_stale or (action == "surface" and pos_stale)):
                pwm = self.neutral          # not enough sensors left for the action
            elif holding_action and pos_stale:
                tau = out.tau_c.copy()
                tau[:3] = 0.0
                F, _sat = self.vehicle.allocator.allocate(tau)
                pwm = self.vehicle.thrusters.force_to_pwm(F)
            else:
                pwm = out.pwm_us
        if not math.isfinite(sum(pwm.tolist())):     # (a NaN or an inf anywhere makes the sum so)
            pwm = self.neutral
            finite_ok, detail = False, "PWM"
        self.last_pwm = pwm
        o = self.out
        if now >= o.next_esc - 1e-9:                 # o.due(now)
            o.send(now, pwm)
        else:
            o.record_sent(now)
        if now - o._last_link_check >= LINK_CHECK_PERIOD_S:
            o.check_link(now)
        # failsafes, on the one snapshot filled in place (failsafe.TickSnapshot)
        if ok:
            ex, ey, ez, ep, et, es = out.e.tolist()
            e_pos = math.sqrt(ex * ex + ey * ey + ez * ez)
            e_att = max(abs(ep), abs(et), abs(es))
            depth = out.rows.item(self._row_eta_hat, 2)   # out.eta_hat[2], without the view
        else:
            e_pos = e_att = 0.0
            depth = self.eta_meas[2].item()
            if not math.isfinite(depth):
                depth = 0.0
        t_m = (now - self.t_mission0) if (mode is _MISSION and self.t_mission0 is not None) else 0.0
        if t_m < 0.0:
            t_m = 0.0
        snap = self._snap
        snap.t = now
        snap.mode = mode._value_
        snap.imu_age_s = imu_age
        snap.pos_age_s = pos_age
        snap.link_ok = o.link_ok
        snap.link_detail = o.link_detail
        snap.finite_ok = finite_ok
        snap.finite_detail = detail
        snap.pos_error_m = e_pos
        snap.att_error_rad = e_att
        snap.depth_m = depth
        snap.mission_elapsed_s = t_m
        snap.mission_limit_s = self.mission_limit
        snap.loop_gap_s = self._loop_gap
        snap.holding = mode is _ARMED or (abort and action == "hold")
        events = self.failsafes.update(snap)
        for ev in events:
            self.note(f"failsafe {ev.name} {ev.kind}: {ev.reason}" + (f" -> {ev.action}" if ev.kind == "triggered" else ""),
                      level="warning" if ev.kind != "resolved" else "info", kind="failsafe",
                      name=ev.name, event=ev.kind, action=ev.action)
            if ev.kind == "triggered" and ev.action != "warn" and self.sm.mode in (Mode.ARMED, Mode.MISSION, Mode.ABORT):
                self._enter_abort(now, ev.action, f"failsafe {ev.name}: {ev.reason}")
        mode_now = self.sm.mode
        # mission end
        if (mode_now is _MISSION and t_m >= self.mission_duration_active - 1e-9
                and mission.mission_done(self.mission_kind, self.ref_obj, self.mission_duration_active, out,
                                         self.cfg.mission.accept_radius_m)):
            self.mission_status = "complete"
            self.missions_completed += 1
            self.hold_ref = mission.hold_at_ref(self.ref_obj.eval(self.mission_duration_active))
            self._transition("complete", f"mission {self.mission_kind} complete after {t_m:.1f} s")
            self.backend.mission_ended(now)
            if self.cfg.sim is not None and self.cfg.sim.exit_when_done:
                self.request_stop("mission complete")
            mode_now = self.sm.mode
        self.t_mission_now = t_m if mode_now is _MISSION else -1.0
        # the truth once a tick (the metrics and the log record both take it)
        self._eta_true = eta_true = self.backend.true_eta()
        mm = self.mission_metrics
        if mm is not None and not mm.final:
            if mode is _MISSION and mode_now is _MISSION:    # the ticks the log marks as mission
                mm.add(t_m, eta_true if (mm.truth and eta_true is not None) else out.eta_hat, ref[0], out.thrust_n)
            if mode_now is not _MISSION:       # the mission ended at this tick
                mm.end(self.mission_status == "complete")
                if self.log is not None:
                    self.log.metrics(now, mm)
            elif self.log is not None and now - self._last_metrics_push >= 1.0:
                self._last_metrics_push = now
                self.log.metrics(now, mm)

    # -- main loop -----------------------------------------------------------------------
    # On a real-time clock the loop runs on its own thread ("control"): absolute-deadline waits
    # (clock.wait_until), real-time priority and CPU affinity where permitted, the collector off
    # while it ticks; asyncio keeps the I/O around it (signals, start-up and shut-down).  On a fast
    # (simulated) clock it runs as a task on the event loop, in lock-step with it: simulated time
    # moves only when the loop advances it.  Either way one tick is _loop_step(), and operator
    # commands reach the loop through between_ticks() and run in _drain_calls() between two ticks.
    def _control_thread(self) -> None:
        try:
            self.realtime_notes = realtime_setup(self.cfg.rt_priority, self.cfg.cpu_affinity)
            if self.cfg.cpu_affinity and f"CPU affinity {sorted(self.cfg.cpu_affinity)}" in self.realtime_notes:
                self._others_off = OthersOff(self.cfg.cpu_affinity)   # its CPUs for this thread alone
                if self._others_off.note:
                    self.realtime_notes.append(self._others_off.note)
            st = self._loop_begin()
            wait, fast_clock, flying, stop = self.clock.wait_until, self.clock.kind == "fast", _FLYING, self._ctl_stop
            gc_off = self.cfg.gc_freeze
            if gc_off:
                gc.disable()                      # frozen start-up objects; young ones collected below
            next_gc = time.monotonic() + 1.0
            gate, now, mono = self.gate, self.clock.now, time.monotonic
            try:
                while not stop.is_set():
                    wait(st.t_next, fast=fast_clock and self.sm.mode in flying)
                    if gate is not None:
                        gate.in_pass = True
                    self._loop_step(st)
                    if gate is not None:          # the next deadline, on CLOCK_MONOTONIC, for the others
                        gate.set_next(mono() + (st.t_next - now()))
                        gate.in_pass = False
                    if gc_off and time.monotonic() >= next_gc:
                        gc.collect(0)             # the young generation, once a second, between ticks
                        next_gc = time.monotonic() + 1.0
            finally:
                if gate is not None:
                    gate.clear()
                if gc_off:
                    gc.enable()
        except BaseException as exc:             # every way out goes through run() -> _shutdown
            self._ctl_error = exc
        finally:
            self._close_calls()
            loop = self._loop
            if loop is not None and not loop.is_closed():
                try:
                    loop.call_soon_threadsafe(self._stop_event.set)
                except RuntimeError:
                    pass

    async def _control_task(self) -> None:
        gc_off = self.cfg.gc_freeze
        try:
            st = self._loop_begin()
            fast_clock, flying, stop = self.clock.kind == "fast", _FLYING, self._ctl_stop
            if gc_off:
                gc.disable()                      # as on the control thread: young ones collected below
            next_gc = time.monotonic() + 1.0
            gate = self.gate
            while not stop.is_set():
                await self.clock.sleep_until(st.t_next, fast=fast_clock and self.sm.mode in flying)
                if gate is not None:              # a worker switched in mid-pass gives the GIL back
                    gate.in_pass = True
                self._loop_step(st)
                if gate is not None:
                    gate.in_pass = False
                if gc_off and time.monotonic() >= next_gc:
                    gc.collect(0)
                    next_gc = time.monotonic() + 1.0
        finally:
            if self.gate is not None:
                self.gate.clear()
            if gc_off:
                gc.enable()
            self._close_calls()

    def _loop_begin(self) -> "_LoopState":
        now = self.clock.now()
        st = _LoopState(t_next=now + self.period, last=now)
        self._t_next = st.t_next
        return st

    def _loop_step(self, st: "_LoopState") -> None:
        """One pass of the loop, just after the wait for ``st.t_next``: skip missed deadlines,
        catch the simulated world up (real-time simulation), tick with the measured dt, timing,
        then what follows the tick and the calls handed over since the last one."""
        period = self.period
        now = self.clock.now()
        late = now - st.t_next
        missed = int(late // period) if late >= period else 0
        if missed:                                # missed deadlines: skip them, no burst
            self.stats.skipped += missed
            st.t_next += missed * period
        self._t_next = st.t_next
        if self._catch_up:                        # real-time simulation: the truth catches up first
            p0 = time.perf_counter()
            self.backend.catch_up(now)
            self.physics_s += time.perf_counter() - p0
        cpu0 = time.thread_time() if self.stats.record else 0.0     # benchmarks: the pass's own CPU
        c0 = time.perf_counter()
        dt = now - st.last
        st.last = now
        self._loop_gap = dt
        if dt > self._stall_threshold:            # a stall: a fault (failsafe loop_stall), then afresh
            self.stalls += 1
            self.reinit_estimation(now, f"control loop stalled {dt * 1e3:.0f} ms")
        self.tick(now, min(dt, self.pipe.max_dt) if dt > 0 else period)
        compute = time.perf_counter() - c0
        prev_start = st.last_start
        st.last_start = now
        st.t_next += period
        self._t_next = st.t_next
        self._apply_commands(now)                # the intake's validated requests, between ticks
        self._after_tick(now, dt, compute, late)
        self._drain_calls()
        # the loop's statistics take the whole pass (tick, log and telemetry hand-off, calls):
        # what a tick costs the loop; the log records the tick itself (compute)
        if prev_start is not None:
            self.stats.add((now - prev_start) - period * (1 + missed), time.perf_counter() - c0, max(0.0, late),
                           (time.thread_time() - cpu0) if self.stats.record else None)

    def _after_tick(self, now: float, dt: float, compute: float, late: float) -> None:
        """What follows a tick: the log record, the watchdog and status, telemetry, auto steps."""
        self._log_tick(now, dt, compute, late)
        if self.notifier.enabled:
            self._notify(compute)
        if self.telemetry is not None and now - self._last_tm >= self._tm_period:
            self._last_tm = now
            # the tick's values taken here, the dicts built on the publisher's thread (snapshot.py)
            cap = snapshot.capture(self, now)
            self.telemetry.offer_later(lambda: snapshot.telemetry_from(self, cap))
        if self._auto is not None:
            self._auto_step(now)
        if (self.sm.mode == Mode.ABORT and self.cfg.sim is not None and self.cfg.sim.exit_when_done
                and now - self.sm.since > 3.0):
            self.request_stop(f"mission aborted ({self.action})")

    def _log_tick(self, now: float, dt: float, compute: float, late: float) -> None:
        """The tick record to the flight log's writer thread (a non-blocking hand-off)."""
        if self.log is not None:              # the log/live hand-off: a tuple on a deque (recorder.T_*)
            self.log.tick((now, self.t_mission_now, self.sm.mode._value_, self.action or "", self.eta_meas.copy(),
                           self.last_out, self.last_ref, self.last_pwm, self.thrusters.output(),
                           now - self._att_t, now - self._pos_t, compute, max(0.0, late),
                           self._eta_true, self.stats.skipped, self.stats.overruns))

    def _notify(self, compute: float) -> None:
        """Watchdog: only from here, only while healthy ticking (no overrun); STATUS= lines."""
        wall = time.monotonic()
        if self._watchdog_period and wall - self._last_wd >= self._watchdog_period / 2 and compute < self.period:
            self.notifier.watchdog()
            self._last_wd = wall
        if wall - self._last_status >= self.cfg.status_interval_s:
            s = self.stats.summary_every(self.clock.now())
            self.notifier.status(
                f"{self.sm.mode.value}{'/' + self.action if self.action else ''} "
                f"{1 / self.period:.0f} Hz ticks={s['ticks']} overruns={s['overruns']} skipped={s['skipped']} "
                f"p99_err={s.get('period_err_p99_us', 0):.0f}us"
                + (" LOG FAILED" if self.log_health_note else ""))
            self._last_status = wall

    def _auto_step(self, now: float) -> None:
        """Auto arm, then start, for ``liva-fsw run --sim`` on a fresh machine."""
        stage, t_at = self._auto
        if now < t_at:
            return
        try:
            if stage == "arm":
                healthy, _ = self.health(now)
                if healthy and self.sm.mode == Mode.IDLE:
                    self._command("arm", {})
                    self._auto = ("start", now + self.cfg.sim.auto_start_after_s)
            elif stage == "start":
                if self.sm.mode == Mode.ARMED:
                    self._command("start", {})
                self._auto = None
        except (CommandError, TransitionError, ValueError) as exc:
            self.note(f"auto {stage} refused: {exc}", level="warning", kind="command")
            self._auto = (stage, now + 0.5)

    def request_stop(self, reason: str) -> None:
        """Stop the daemon (any thread): the control thread ends after its tick, then run()
        goes through the shut-down path."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self._ctl_stop.set()
        if self._stop_event is not None and self._loop is not None:
            try:
                on_loop = asyncio.get_running_loop() is self._loop
            except RuntimeError:
                on_loop = False
            if on_loop:
                self._stop_event.set()
            else:
                try:
                    self._loop.call_soon_threadsafe(self._stop_event.set)
                except RuntimeError:           # the event loop is closed: nothing waits any more
                    pass

    async def _confirm_neutral(self, timeout: float) -> bool:
        """Command neutral until the board reports neutral on every channel (or timeout)."""
        return await self.out.confirm_neutral(self.clock, self.backend.catch_up if self._catch_up else None, timeout)

    # -- start-up and shut-down ----------------------------------------------------------
    async def _startup(self) -> None:
        loop = asyncio.get_running_loop()
        for drv in (self.thrusters, self.attitude, self.position):
            await loop.run_in_executor(None, drv.open)
        # a real-time clock: the loop has the backend catch its simulated world (if any) up to the
        # clock at every tick (physics on the loop's thread: it can never fall behind the loop or
        # starve for the GIL)
        self._catch_up = self.clock.kind == "realtime"
        self.backend.start()
        # every (re)start begins with neutral, confirmed by the board
        self.neutral_confirmed = await self._confirm_neutral(self.cfg.neutral_confirm_timeout_s)
        if not self.neutral_confirmed:
            raise RuntimeError("thruster output did not confirm neutral PWM at start-up")
        self.log = await loop.run_in_executor(None, self._make_recorder)
        for msg, level in getattr(self, "_recorder_notes", []):
            self.note(msg, level=level, kind="log")
        if self.log is not None:
            self.log.gate = self.gate
            if self.log.live is not None:
                self.live_url = self.log.live.url
        if self.cfg.telemetry.enabled:
            from liva_fsw.app.telemetry import Telemetry
            self.telemetry = await loop.run_in_executor(
                None, lambda: Telemetry(self.cfg.vehicle_id, self.cfg.telemetry, intake=self.intake))
            self.telemetry.gate = self.gate

    def _make_recorder(self):
        """The flight log and live view (liva_fsw/app/log/setup.py); runs in the executor."""
        from liva_fsw.app.log.setup import recorder_for
        return recorder_for(self)

    def _log_health(self, message: str, level: str) -> None:
        """From the recorder's thread: the log failed or resumed (policy: keep flying and say so)."""
        def on_loop():
            self.log_health_note = message if level != "info" else ""
            self.note(message, level=level, kind="log")
        if self._loop is not None:
            self._loop.call_soon_threadsafe(on_loop)

    async def run(self) -> int:
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
            except (NotImplementedError, RuntimeError):
                pass
        try:
            self.notifier.status("starting drivers")
            self._rt_process_setup()
            self._cpu_latency_setup()
            await self._startup()
            self._transition("booted", "drivers up, neutral confirmed")
            if self.cfg.sim is not None and self.cfg.sim.auto_arm:
                self._auto = ("arm", self.clock.now() + 0.3)
            if self.cfg.gc_freeze:
                gc.collect()
                gc.freeze()
            # the loop thread must get the GIL back quickly from the log, telemetry and driver
            # threads: CPython only forces a switch every switch interval (5 ms by default)
            self._old_switch = sys.getswitchinterval()
            sys.setswitchinterval(self.cfg.gil_switch_interval_s)
            self._start_control_loop()
            # READY once the loop has really ticked
            while self.stats.ticks < 10 and self._control_alive():
                await asyncio.sleep(0.001 if self.clock.kind == "realtime" else 0)
            if self._control_alive():
                self.ready = True
                self.notifier.ready(f"ticking at {self.cfg.control_rate_hz:g} Hz, state {self.sm.mode.value}")
                self.say(f"ready: {self.cfg.control_rate_hz:g} Hz loop, ESC at {self.cfg.esc_rate_hz:g} Hz, "
                         f"clock {self.clock.kind}, vehicle '{self.cfg.vehicle_id}'"
                         + (f", log {self.log_path}" if self.log_path and self.cfg.log.enabled else "")
                         + (f", live view {self.live_url}" if self.live_url else "")
                         + (f"; control thread: {', '.join(self.realtime_notes)}" if self.realtime_notes else "")
                         + (f"; other threads: {', '.join(self.realtime_notes_process)}"
                            if self.realtime_notes_process else "")
                         + (f"; {self.cpu_latency_note}" if self.cpu_latency_note else ""))
            await self._stop_event.wait()
            await self._join_control_loop()
            if self._ctl_error is not None:
                raise self._ctl_error
        except Exception as exc:
            self.exit_code = EXIT_ERROR
            self.stop_reason = self.stop_reason or f"error: {type(exc).__name__}: {exc}"
            self.note(f"unhandled exception: {type(exc).__name__}: {exc}", level="fatal", kind="error",
                      traceback=traceback.format_exc())
        finally:
            await self._join_control_loop()
            await self._shutdown()
        return self.exit_code

    def _start_control_loop(self) -> None:
        """The control thread on a real-time clock, a task on the event loop on a fast one."""
        with self._ctl_lock:
            self._ctl_open = True
        if self.clock.kind == "realtime":
            self._ctl_thread = threading.Thread(target=self._control_thread, name="control", daemon=True)
            self._ctl_thread.start()
        else:
            self._ctl_task = asyncio.create_task(self._control_task(), name="control-loop")
            self._ctl_task.add_done_callback(lambda _t: self._stop_event.set())

    def _control_alive(self) -> bool:
        if self._ctl_thread is not None:
            return self._ctl_thread.is_alive()
        return self._ctl_task is not None and not self._ctl_task.done()

    async def _join_control_loop(self) -> None:
        """Stop the control loop and wait for it (its current tick ends first)."""
        self._ctl_stop.set()
        th, task = self._ctl_thread, self._ctl_task
        if th is not None:
            while th.is_alive():
                await asyncio.sleep(0.001)
        if task is not None:
            if not task.done():
                try:
                    await task
                except asyncio.CancelledError:
                    pass
                except Exception as exc:
                    if self._ctl_error is None:
                        self._ctl_error = exc
            elif not task.cancelled() and task.exception() is not None and self._ctl_error is None:
                self._ctl_error = task.exception()

    async def _shutdown(self) -> None:
        loop = asyncio.get_running_loop()
        reason = self.stop_reason or "stopped"
        self.notifier.status(f"stopping: {reason}; commanding neutral")
        ok = False
        try:
            ok = await self._confirm_neutral(self.cfg.neutral_confirm_timeout_s)
        except Exception as exc:
            self.note(f"neutral on exit failed: {exc}", level="error", kind="error")
        self.neutral_confirmed = ok
        if ok:
            self.note(f"neutral PWM confirmed by the thruster output ({reason})", kind="shutdown")
        else:
            self.note(f"neutral PWM NOT confirmed by the thruster output ({reason})", level="error", kind="shutdown")
            if self.exit_code == EXIT_OK:
                self.exit_code = EXIT_NOT_NEUTRAL
        self.notifier.stopping(f"neutral {'confirmed' if ok else 'NOT confirmed'}; {reason}")
        self.intake.drain(f"the daemon is stopping ({reason})")
        if self.telemetry is not None:
            try:
                self.telemetry.event({"t": self.clock.now(), "kind": "shutdown", "message": reason,
                                      "neutral_confirmed": ok})
                await loop.run_in_executor(None, self.telemetry.close)
            except Exception:
                pass
            self.telemetry = None
        if self.log is not None:
            if self.mission_metrics is not None and not self.mission_metrics.final:
                self.log.metrics(self.clock.now(), self.mission_metrics)    # the mission so far, to the last tick
            self.log.event(self.clock.now(), f"exit: {reason}; neutral {'confirmed' if ok else 'NOT confirmed'}",
                           level="info" if ok else "error", name="shutdown")
        # every driver is closed whatever the log and telemetry do (a full disk, a stuck writer)
        for drv in (self.position, self.attitude, self.thrusters):
            try:
                await loop.run_in_executor(None, drv.close)
            except Exception as exc:       # noqa: BLE001 - the next driver is closed all the same
                self.say(force=True, msg=f"closing the {getattr(drv, 'role', type(drv).__name__)} driver failed: {type(exc).__name__}: {exc}")
        if self.log is not None:
            log, self.log = self.log, None
            # on a thread of its own, not the executor: a log stuck on a hung disk must not hold up
            # the exit (the executor is joined at exit, a daemon thread is not)
            closer = threading.Thread(target=log.close, name="log-close", daemon=True)
            closer.start()
            t_end = time.monotonic() + 10.0
            while closer.is_alive() and time.monotonic() < t_end:
                await asyncio.sleep(0.005)
            if closer.is_alive():
                self.say(force=True, msg=f"the flight log did not close within 10 s ({log.health.get('file')}); "
                                         "leaving it: the next start recovers it")
            h = self.final_log_health = log.health
            if not h.get("ok", True):
                self.say(force=True, msg=f"flight log: {h.get('state')}: {h.get('error')} ({h.get('file')})")
        self.backend.close()
        self.notifier.close()
        if getattr(self, "_old_switch", None):
            sys.setswitchinterval(self._old_switch)
        self._rt_process_restore()

    def _rt_process_setup(self) -> None:
        """With ``rt_priority`` on a real-time clock: the daemon's other threads (the log writer,
        zenoh's, the drivers', started after this from the main thread and inheriting its policy)
        get SCHED_FIFO ``rt_priority - 10`` (at least 1), below the control thread.  They hold the
        GIL the control thread needs: at normal priority any other process on the machine could
        preempt one of them while it holds the GIL, and the control thread would wait on it
        (priority inversion through the GIL, measured by ``liva-fsw bench loop``).  The main
        thread's policy is put back by the shut-down."""
        self._rt_saved = None
        if not self.cfg.rt_priority or self.clock.kind != "realtime" or not hasattr(os, "sched_getscheduler"):
            return
        try:
            self._rt_saved = (os.sched_getscheduler(0), os.sched_getparam(0))
        except OSError:
            return
        notes = realtime_setup(max(1, self.cfg.rt_priority - 10), ())
        self.realtime_notes_process = [n for n in notes if "SCHED_FIFO" in n]

    def _cpu_latency_setup(self) -> None:
        """On a real-time clock, unless ``cpu_latency_us`` is -1: hold a PM QoS CPU latency
        request (``/dev/cpu_dma_latency``) until the shut-down, so that no CPU sleeps in an idle
        state that takes longer than that to leave at the next deadline.  Not permitted is a
        note, never a failure."""
        if self.clock.kind != "realtime" or self.cfg.cpu_latency_us < 0:
            return
        self._cpu_latency = CpuLatencyRequest(self.cfg.cpu_latency_us)
        self.cpu_latency_note = self._cpu_latency.open()
        if self._cpu_latency.fd is None:
            self._cpu_latency = None

    def _rt_process_restore(self) -> None:
        if self._others_off is not None:
            self._others_off.restore()
            self._others_off = None
        if self._cpu_latency is not None:
            self._cpu_latency.close()
            self._cpu_latency = None
        saved = getattr(self, "_rt_saved", None)
        if saved is not None:
            try:
                os.sched_setscheduler(0, saved[0], saved[1])
            except OSError:
                pass
            self._rt_saved = None


def run_daemon(daemon: Daemon) -> int:
    loop = new_event_loop()
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(daemon.run())
    finally:
        try:
            loop.run_until_complete(loop.shutdown_default_executor())
        except Exception:
            pass
        loop.close()
