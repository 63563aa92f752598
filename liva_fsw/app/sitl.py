"""Software in the loop: the flight daemon with its REAL drivers against simulated peers on real
transports (``liva-fsw sitl``), the way ArduPilot's SITL runs the autopilot against a simulator.

In one process:

* the simulated vehicle (:class:`liva_fsw.sim.world.SimWorld`, the plant and the scenario's
  seeded realisation, in the daemon's :class:`~liva_fsw.sim.backend.SimBackend`) steps in real
  time on its own thread (the daemon's loop also brings it up to date before each tick, as in
  ``liva-fsw run --sim --realtime``);
* the simulated ArduSub board (:mod:`liva_fsw.sim.ardusub`) on UDP 127.0.0.1: its
  ``on_output`` callback hands every output tick (its ~50 Hz passthrough, with ArduSub's latency)
  to the plant, so the vehicle feels the thrust the board outputs, when it outputs it; its
  ``ATTITUDE`` and depth come from the plant;
* the simulated VN-100 (:mod:`liva_fsw.sim.vn100`) on a pty, streaming the plant's attitude and
  rates (plus the scenario's measurement noise) in whatever output the driver configures;
* the daemon with the real ``mavlink`` thruster driver (``udpout:127.0.0.1:<port>``, ESC rate
  50 Hz) and the real ``vn100`` attitude driver (binary output at 200 Hz, 921600 baud set at
  start-up), position from the in-process ``sim`` driver (ideal: 1 kHz, no latency, so that the
  comparison with ``liva-fsw sim`` isolates the real transports), or the config's own position
  driver when it names another (``--config liva_fsw/data/daemon_sim_camera.toml``: rendered
  camera frames through the pose mapper).

With ``board_url`` (``liva-fsw sitl --board URL``) the same flight runs against an external
board -- a real ArduSub SITL (``tcp:127.0.0.1:5760``, its SERIAL0) or a bench autopilot on a
serial port -- instead of the simulated one: the thruster driver talks to it, and the plant is fed
from that board's SERVO_OUTPUT_RAW, read on an independent monitor link (``monitor_url``, e.g.
SITL's SERIAL1 ``tcp:127.0.0.1:5762``, at up to 333 Hz) or, without one, on the driver's own link
(at the driver's SERVO_OUTPUT_RAW rate).  The board's own simulator (SITL's physics) is not used:
our plant flies on what the board outputs.

Latency probe (``Sitl.latency()``): every PWM the daemon hands to the MAVLink driver is recorded
with the VN-100 sample the tick used (its TimeStartup); the simulated VN-100 logs when it wrote each
frame to the pty and the simulated board logs when each override arrived and when its outputs
changed.  Matching them gives sensor frame written -> override received by the board (and -> the
board's output), all on CLOCK_MONOTONIC.  Against an external board only the output side is known
(when the monitor saw it).
"""
from __future__ import annotations

import bisect
import dataclasses
import math
import os
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
import numpy as np  # noqa: E402

from liva_fsw.core.constants import STANDARD_GRAVITY_M_S2  # noqa: E402
from liva_fsw.sim.vn100 import specific_force_at_rest  # noqa: E402

#: ``liva-fsw sitl`` exit code when no mission was flown (held before it started: the one-line
#: reason says by which check and why), so there are no mission metrics
EXIT_NO_MISSION = 4
#: The daemon's health checks that gate the auto arm, by the failsafe whose threshold they use
HEALTH_CHECKS = {"IMU": "stale_imu", "position": "stale_position", "thruster link": "thruster_link",
                 "estimator": None}


class BoardActuator:
    """What the simulated board outputs, as the plant's actuator (``SimWorld.set_actuator``).

    ``on_output`` (the board's thread, at every output tick) stamps the outputs with the world's
    clock; ``_apply(t)`` (the world's physics step) returns the outputs in force at t, so a world
    that runs a little behind still applies each output from the instant the board produced it."""

    def __init__(self, n: int, neutral: float, servo_outputs=(1, 2, 3, 4, 5, 6)):
        self.n = n
        self.neutral = float(neutral)
        self.idx = [o - 1 for o in servo_outputs]
        self.world = None
        self._q: deque = deque(maxlen=256)
        self._lock = threading.Lock()
        self.ticks = 0

    def on_output(self, t_board: float, pwm16: np.ndarray) -> None:
        w = self.world
        if w is None:
            return
        p = np.asarray(pwm16, float)[self.idx]
        p = np.where(p > 0, p, self.neutral)        # no pulse: the ESC sits at neutral (no thrust)
        with self._lock:
            self._q.append((w.now(), p))
            self.ticks += 1

    def _apply(self, t: float):
        with self._lock:
            for ts, p in reversed(self._q):
                if ts <= t + 1e-12:
                    return p
        return None


class LaunchHold:
    """The simulated vehicle held at rest at the mission's start pose until the mission starts
    (a "sensor" of the world: ``_sample_now`` after every physics step), as a vehicle is held at
    its start point in the water until it is armed and sent.  Without it the vehicle drifts while
    the daemon boots and arms (it floats ~2 m up in a few seconds at neutral thrust) and the
    placement at mission start (``[sim] place_at_start``) is a jump of metres, which the ideal
    position source hides but a camera cannot: its last fix before the jump is of the old place,
    and the estimator, reset at the start, takes the jump for a velocity."""

    def __init__(self, eta0: np.ndarray):
        self.eta0 = np.asarray(eta0, float).copy()

    def _sample_now(self, _t: float, world) -> None:
        if world.t_scenario0 is None:
            world.plant.eta = self.eta0.copy()
            world.plant.nu = np.zeros(6)

    def _resample(self, _t: float, _world) -> None:
        pass


class BoardMonitor:
    """SERVO_OUTPUT_RAW of an external board, for the plant: on an independent monitor link
    (system id 254, not the board's SYSID_MYGCS, asking for 400 Hz: ArduPilot gives 333) or on
    the thruster driver's own link (shared: the driver's url and system id)."""

    def __init__(self, url: str, baud: int, on_output, *, shared_options: dict | None = None, clock=time.monotonic):
        from liva_fsw.core.ports import options_section
        from liva_fsw.drivers.mavlink.link import MavLink, acquire_link, link_options
        self.on_output = on_output
        self.shared = shared_options is not None
        self.log: deque = deque(maxlen=400000)        # (t_mono, outputs 1..16)
        self.reports = 0
        if self.shared:
            # the very link the thruster driver will acquire (same url and system id): made with the
            # driver's clock, since the link stamps what the driver judges
            self.link = acquire_link(link_options(options_section(shared_options, "thrusters")), clock)
        else:
            self.link = MavLink(url, baud, sysid=254, compid=190, clock=clock, link_timeout_s=1.0,
                                heartbeat_timeout_s=3.0)
        self.url = url
        self.link.subscribe("SERVO_OUTPUT_RAW", self._on_raw)

    def start(self, timeout_s: float = 15.0) -> "BoardMonitor":
        self.link.wait_board(timeout_s)
        if not self.shared:
            self.link.request_stream("SERVO_OUTPUT_RAW", 400.0)
        return self

    def _on_raw(self, m, t):
        pwm = np.array([getattr(m, f"servo{i}_raw", 0) for i in range(1, 17)], dtype=float)
        self.reports += 1
        self.log.append((time.monotonic(), tuple(int(v) for v in pwm)))
        self.on_output(t, pwm)

    def stats(self) -> dict:
        log = list(self.log)
        hz = (len(log) - 1) / (log[-1][0] - log[0][0]) if len(log) > 2 and log[-1][0] > log[0][0] else None
        return {"url": self.url, "shared_with_driver": self.shared, "reports": self.reports,
                "reports_hz": round(hz, 1) if hz else None}

    def close(self) -> None:
        from liva_fsw.drivers.mavlink.link import release_link
        self.link.remove(self._on_raw)
        if self.shared:
            release_link(self.link)
        else:
            self.link.close()


class Sitl:
    """Peers, world and daemon of one SITL flight.  ``start_peers()``, ``make_daemon()``, ``fly()``
    (or :meth:`run` for all of it), ``close()``.  ``board_url``: an external board instead of the
    simulated one (``monitor_url``: its independent monitor link; ``board_baud`` for serial)."""

    def __init__(self, *, controller: str = "hybrid", scenario: str = "tracking", seed: int = 1,
                 duration_s: float = 100.0, log_path: str | Path | None = None, telemetry: bool = False,
                 quiet: bool = False, vn_output: str = "binary", vn_rate_hz: int = 200,
                 vn_baud: int = 921600, config: str | None = None, stale_imu_s: float = 0.3,
                 live: bool = True, live_port: int | None = None,
                 board_url: str | None = None, board_baud: int = 115200, monitor_url: str | None = None,
                 board_params_file: str | None = None,
                 trajectory: str | None = None, start_timeout_s: float = 60.0):
        self.controller, self.scenario, self.seed = controller, scenario, int(seed)
        self.trajectory = trajectory            # None: the scenario's reference
        self.duration_s = float(duration_s)
        self.log_path = log_path
        self.telemetry = telemetry
        self.quiet = quiet
        self.vn_output, self.vn_rate_hz, self.vn_baud = vn_output, int(vn_rate_hz), int(vn_baud)
        self.config = config
        self.stale_imu_s = float(stale_imu_s)
        self.live, self.live_port = bool(live), live_port     # the Foxglove live view ([live] of the config)
        self.board_url, self.board_baud, self.monitor_url = board_url, int(board_baud), monitor_url
        self.board_params_file = board_params_file
        self.monitor: BoardMonitor | None = None
        self.board = None
        self.vn = None
        self.daemon = None
        self.world = None
        # the mission must have started this long after the daemon is ready (auto arm and start
        # wait for healthy sensors): otherwise the flight is stopped and says what held it
        self.start_timeout_s = float(start_timeout_s)
        self.no_mission_reason: str | None = None
        self.mission_started = False
        self._tmp = tempfile.mkdtemp(prefix="liva-sitl-")
        self._cmd_log: deque = deque(maxlen=400000)   # (t_mono, t_sensor of the tick's IMU sample, pwm key)
        self._tick_sample = None

    # -- the peers ---------------------------------------------------------------------------
    def _truth(self, _t):
        w = self.world
        if w is None:
            return np.zeros(3), np.zeros(3), np.array([0.0, 0.0, -STANDARD_GRAVITY_M_S2])
        eta, nu, noise = w.plant.eta.copy(), w.plant.nu.copy(), w.noise
        euler = eta[3:6] + noise[3:6]
        phi, th = float(euler[0]), float(euler[1])
        return euler, nu[3:6], specific_force_at_rest(phi, th)

    def _vehicle_state(self, _t):
        w = self.world
        if w is None:
            return {}
        eta, nu = w.plant.eta.copy(), w.plant.nu.copy()
        return {"euler": eta[3:6], "rates": nu[3:6], "depth_m": float(eta[2])}

    def start_peers(self) -> None:
        from liva_fsw.core.vehicle import load_vehicle
        from liva_fsw.sim.ardusub import ArduSubBoard
        from liva_fsw.sim.vn100 import SimVn100
        self.vehicle = load_vehicle(None)
        tm = self.vehicle.thrusters
        self.actuator = BoardActuator(tm.n, tm.pwm_neutral_us)
        if self.board_url is None:
            self.board = ArduSubBoard.udp(vehicle_state=self._vehicle_state, on_output=self.actuator.on_output).start()
        elif self.monitor_url is not None:     # the external board's outputs, on an independent link
            self.monitor = BoardMonitor(self.monitor_url, self.board_baud, self.actuator.on_output).start()
        # else: on the driver's own link, made with the daemon's clock in make_daemon()
        # factory defaults ($VNYMR at 40 Hz, 115200 baud): the driver configures it at start-up;
        # no noise of its own: the scenario's measurement noise is in the truth
        self.vn = SimVn100(self._truth, noise_euler_deg=0.0, noise_rate=0.0, noise_accel=0.0).start()

    # -- the daemon --------------------------------------------------------------------------
    def build_config(self):
        from liva_fsw.app.daemon.config import DriverSpec, load_daemon_config
        from liva_fsw.sim.scenarios import load_scenario
        cfg = load_daemon_config(self.config)
        tm = self.vehicle.thrusters
        att = DriverSpec("vn100", {"port": self.vn.port, "baud": 115200, "target_baud": self.vn_baud,
                                   "output": self.vn_output, "rate_hz": self.vn_rate_hz})
        thr = DriverSpec("mavlink", self._thruster_options())
        # position: the ideal in-process twin, unless the config names another position source
        # (daemon_sim_camera.toml: the rendered pool camera through the real pose mapper)
        pos = (cfg.position if cfg.position.name != "sim"
               else DriverSpec("sim", {"rate_hz": 1000.0, "latency_s": 0.0}))
        sim = dataclasses.replace(cfg.sim, clock="realtime", scenario=self.scenario, seed=self.seed,
                                  auto_arm=True, exit_when_done=True)
        mission = dataclasses.replace(cfg.mission, duration_s=self.duration_s,
                                      trajectory=self.trajectory or load_scenario(self.scenario).reference)
        tel = dataclasses.replace(cfg.telemetry, enabled=bool(self.telemetry))
        # The IMU now travels through threads of this one process (simulated VN-100, pty, the
        # driver's reader): a stall of the whole process on a shared machine (measured up to
        # ~140 ms at a load average of 3.5 on 2 cores) ages the newest sample while the in-process
        # sim drivers cannot go stale.  SITL uses max(configured, stale_imu_s) for the threshold.
        fs = dict(cfg.failsafes)
        if "stale_imu" in fs:
            fs["stale_imu"] = dataclasses.replace(fs["stale_imu"],
                                                  threshold=max(fs["stale_imu"].threshold, self.stale_imu_s))
        # the gains for the real sensor path (wider attitude window for a 200 Hz IMU) unless the
        # config names its own
        gains_file = cfg.gains_file or str(vehicle_gains_path(self.controller))
        live = dataclasses.replace(cfg.live, enabled=cfg.live.enabled and self.live,
                                   port=cfg.live.port if self.live_port is None else int(self.live_port))
        return cfg.with_(esc_rate_hz=1000.0, controller=self.controller, attitude=att, thrusters=thr,
                         gains_file=gains_file, live=live,
                         position=pos, sim=sim, mission=mission, telemetry=tel, failsafes=fs)

    def _thruster_options(self) -> dict:
        tm = self.vehicle.thrusters
        opts = {"rate_hz": 50.0, "pwm_min_us": tm.pwm_min_us, "pwm_neutral_us": tm.pwm_neutral_us,
                "pwm_max_us": tm.pwm_max_us}
        if self.board_url is None:
            opts.update(url=self.board.url, params_file=os.path.join(self._tmp, "orig_params.json"))
        else:
            # an external board keeps its originals where the driver keeps them for the vehicle (never a
            # temporary directory) and gets them back when the flight ends
            opts.update(url=self.board_url, baud=self.board_baud, restore_on_close=True, connect_timeout_s=15.0)
            if self.board_params_file:
                opts["params_file"] = self.board_params_file
        return opts

    def make_daemon(self):
        from liva_fsw.app.daemon import Daemon
        from liva_fsw.sim.backend import SimBackend
        cfg = self.build_config()
        log = self.log_path or os.path.join(cfg.log.dir, time.strftime(f"{cfg.vehicle_id}-sitl-%Y%m%d-%H%M%S.mcap"))
        backend = SimBackend(cfg)
        d = Daemon(cfg, backend=backend, log_path=log, quiet=self.quiet)
        w = backend.world                 # built for the in-process position twin
        self.daemon, self.world = d, w
        if self.board_url is not None and self.monitor is None:
            self.monitor = BoardMonitor(self.board_url, self.board_baud, self.actuator.on_output,
                                        shared_options=self._thruster_options(), clock=backend.now)
        self.actuator.world = w
        w.set_actuator(self.actuator)
        self._start_at_reference(w, cfg)
        # the world steps on its own thread from now on (the daemon's loop also catches it up)
        w.start_realtime(threaded=True)
        self._probe(d)
        return d

    def _start_at_reference(self, w, cfg) -> None:
        """The world's initial condition is the scenario's reference at t = 0 plus its initial
        error; with ``--trajectory`` the flown reference's start replaces the scenario's (the
        pool-sized r1-pool starts 0.5 m above r1), and the vehicle is held there until the
        mission starts (:class:`LaunchHold`)."""
        from liva_fsw.core.trajectory import reference
        if cfg.mission.trajectory in ("r1", "r2", "r1-pool", "r2-pool"):
            r_scen = np.asarray(reference(w.scenario.reference).eval(0.0)[0], float)
            r_flown = np.asarray(reference(cfg.mission.trajectory).eval(0.0)[0], float)
            with w.lock:
                w.rl.eta0 = w.rl.eta0 - r_scen + r_flown
                w.plant.eta = w.rl.eta0.copy()
                w.plant.nu = np.zeros(6)
        w.attach(LaunchHold(w.rl.eta0))

    def _probe(self, d) -> None:
        """Record which IMU sample each PWM handed to the MAVLink driver was computed from."""
        att, thr = d.attitude, d.thrusters
        latest0, command0 = att.latest, thr.command

        def latest():
            s = latest0()
            self._tick_sample = s
            return s

        def command(pwm):
            out = command0(pwm)
            s = self._tick_sample
            if s is not None and s.t_sensor is not None:
                self._cmd_log.append((time.monotonic(), s.t_sensor, tuple(int(round(v)) for v in out)))
            return out

        att.latest = latest
        thr.command = command

    def describe(self) -> str:
        if self.board is None:
            mon = (f"monitor link {self.monitor_url}" if self.monitor_url else "the driver's own link")
            head = (f"[sitl] external board: {self.board_url} (the plant feels its SERVO_OUTPUT_RAW, read on {mon})")
        else:
            port = self.board.transport.port
            head = f"[sitl] simulated ArduSub board: MAVLink 2 on UDP 127.0.0.1:{port} (driver url {self.board.url})"
        return head + f"\n[sitl] simulated VN-100: serial port {self.vn.port}"

    def fly(self) -> int:
        from liva_fsw.app.daemon import run_daemon
        done = threading.Event()
        guard = threading.Thread(target=self._start_guard, args=(done,), name="sitl-start-guard", daemon=True)
        guard.start()
        try:
            return run_daemon(self.daemon)
        finally:
            done.set()
            guard.join(2.0)

    def _start_guard(self, done: threading.Event) -> None:
        """Stop the daemon when its mission has not started ``start_timeout_s`` after it is ready
        (the auto arm waits for healthy sensors: a camera that never delivers a fresh fix holds it
        for ever), with the check that held it as the stop reason."""
        from liva_fsw.app.daemon.state import Mode
        d = self.daemon
        t_ready = None
        while not done.wait(0.1):
            if d.sm.mode in (Mode.MISSION,) or d.t_mission0 is not None or d.missions_completed:
                self.mission_started = True
                return
            if not d.ready:
                continue
            t_ready = time.monotonic() if t_ready is None else t_ready
            if time.monotonic() - t_ready >= self.start_timeout_s:
                self.no_mission_reason = (f"mission not started {self.start_timeout_s:g} s after the daemon was "
                                          f"ready, mode {d.sm.mode.value}: {self._held_reason()}")
                d.request_stop(f"no mission: {self.no_mission_reason}")
                return

    def _held_reason(self) -> str:
        """Why the mission has not started: the first failsafe that triggered, else the health
        checks that keep the auto arm back (with the failsafe whose threshold each uses), and the
        position source's own reason when it has no fix."""
        d = self.daemon
        now = d.clock.now()
        mode = d.sm.mode.value
        trig = [e for e in list(d.events) if e.get("kind") == "failsafe" and e.get("event") == "triggered"]
        if trig:
            why = f"held by failsafe {trig[0].get('name')} ({trig[0]['message']})"
        else:
            try:
                healthy, probs = d.health(now)
            except Exception as exc:      # noqa: BLE001 - drivers already closed: say so, never raise
                healthy, probs = False, f"health unknown ({type(exc).__name__}: {exc})"
            if healthy:
                why = f"sensors healthy now but the auto arm/start did not happen (mode {mode})"
            else:
                parts = []
                for p in probs.split("; "):
                    name = next((v for k, v in HEALTH_CHECKS.items() if p.startswith(k)), None)
                    parts.append(f"{p} (the {name} failsafe's limit)" if name else p)
                why = "auto arm refused: " + "; ".join(parts)
        pos = d.position
        try:
            fix = pos.latest()
        except Exception:                 # noqa: BLE001 - a closed driver: no fix to speak of
            fix = None
        detail = []
        if fix is not None:
            detail.append(f"newest position fix {now - fix.t:.2f} s old")
        reason = pos.no_fix_reason() if hasattr(pos, "no_fix_reason") else None
        if reason and (fix is None or now - fix.t > d.cfg.failsafes["stale_position"].threshold):
            detail.append(f"position source: {reason}")
        st = pos.stats() if hasattr(pos, "stats") else {}
        if isinstance(st, dict) and "fix_rate_hz" in st:
            fr = st.get("fix_rate_hz")
            detail.append(f"camera {st.get('fixes', 0)} fixes of {st.get('captures', 0)} captures"
                          + (f" ({fr:.1f} Hz)" if fr else ""))
        return why + (" [" + "; ".join(detail) + "]" if detail else "")

    def close(self) -> None:
        for p in (self.vn, self.board, self.monitor):
            if p is not None:
                try:
                    p.close()
                except Exception:
                    pass
        import shutil
        shutil.rmtree(self._tmp, ignore_errors=True)     # the simulated board's saved parameters

    # -- results -----------------------------------------------------------------------------
    def metrics(self) -> dict | None:
        """The flight's metrics, or None (``no_mission_reason`` then says why in one line)."""
        d = self.daemon
        if d is None or not d.log_path or not Path(d.log_path).exists():
            self.no_mission_reason = self.no_mission_reason or "no flight log to compute metrics from"
            return None
        from liva_fsw.app.cli.log import flight_metrics
        try:
            met = flight_metrics(d.log_path)
        except ValueError:                 # the log holds no mission: say what held it
            if self.no_mission_reason is None:
                self.no_mission_reason = (f"the mission never started: {self._held_reason()} "
                                          f"(stop reason: {d.stop_reason or 'none'})")
            return None
        pos_stats = d.position.stats() if hasattr(d.position, "stats") else {}
        met.update(stop_reason=d.stop_reason, neutral_confirmed=bool(d.neutral_confirmed),
                   missions_completed=d.missions_completed, timing=d.stats.summary(),
                   drivers={"attitude": _jsonable(d.attitude.stats()), "thrusters": _jsonable(d.thrusters.stats()),
                            "position": _jsonable(pos_stats)},
                   board=({"apply_ticks": self.board.apply_ticks, "rejected_overrides": self.board.rejected_overrides,
                           "overrides_received": len(self.board.override_log)} if self.board is not None else
                          {"external": self.board_url, "monitor": self.monitor.stats() if self.monitor else None}),
                   vn100=_jsonable(self.vn.stats()),
                   failsafe_events=[e["message"] for e in d.events if e.get("kind") == "failsafe"])
        # effort beside tracking: the chatter figure (TV of PWM per second, time at a rail) and
        # the range of what the daemon commanded during the mission (at the control rate)
        from liva_fsw.app.cli.log import flight_chatter, mission_arrays
        try:
            a, info = mission_arrays(d.log_path)
            met["chatter"] = flight_chatter(a, info["metadata"])
            pwm = np.asarray(a.get("pwm_us"), float)
            met["mission_pwm_us"] = ({"finite": bool(np.all(np.isfinite(pwm))), "min": float(np.nanmin(pwm)),
                                      "max": float(np.nanmax(pwm)), "ticks": int(pwm.shape[0])}
                                     if pwm.ndim == 2 and pwm.size else None)
        except (ValueError, KeyError) as exc:
            met["chatter"] = None
            met["mission_pwm_us"] = None
            met["chatter_error"] = str(exc)
        met["stale_position_events"] = sum(1 for e in d.events if e.get("kind") == "failsafe"
                                           and e.get("name") == "stale_position" and e.get("event") == "triggered")
        return met

    def latency(self) -> dict:
        """IMU frame written to the pty -> the override computed from it received by the board
        (and -> the board's output), over the mission's commands."""
        d = self.daemon
        if self.board is None:
            return self._latency_external()
        # list(): a copy taken at once (the peers' threads may still be appending)
        t_write = {i: t for i, t, _ in list(self.vn.write_log)}
        frame_t: dict[int, float] = {}
        for i, k in list(self.vn.frame_keys):
            if k is not None and k[0] == "t_ns" and i in t_write:
                frame_t[int(round(k[1] / 1000))] = t_write[i]
        rx: dict[tuple, list] = {}
        for t_rx, _sys, fields in list(self.board.override_log):
            rx.setdefault(tuple(int(v) for v in fields[:6]), []).append(t_rx)
        outs: dict[tuple, list] = {}
        for t_o, o in list(self.board.output_log):
            outs.setdefault(tuple(int(v) for v in o[:6]), []).append(t_o)
        neutral = tuple(int(round(v)) for v in d.neutral)
        lat_rx, lat_out, cmd_part, link_part, unmatched = [], [], [], [], 0
        for t_cmd, t_sensor, key in self._cmd_log:
            if key == neutral:
                continue
            tw = frame_t.get(int(round(t_sensor * 1e6)))
            lst = rx.get(key)
            if tw is None or not lst:
                unmatched += 1
                continue
            j = bisect.bisect_left(lst, t_cmd)
            if j >= len(lst) or lst[j] - t_cmd > 0.5:
                unmatched += 1
                continue
            lat_rx.append(lst[j] - tw)
            cmd_part.append(t_cmd - tw)
            link_part.append(lst[j] - t_cmd)
            lo = outs.get(key)
            if lo:
                k = bisect.bisect_left(lo, lst[j])
                if k < len(lo) and lo[k] - lst[j] < 0.5:
                    lat_out.append(lo[k] - tw)

        def stat(a):
            if not a:
                return None
            a = np.asarray(a) * 1e3
            return {"median_ms": round(float(np.median(a)), 2), "p99_ms": round(float(np.percentile(a, 99)), 2),
                    "max_ms": round(float(a.max()), 2), "n": int(a.size)}
        try:
            load = round(os.getloadavg()[0], 2)
        except OSError:
            load = None
        return {"control_rate_hz": d.cfg.control_rate_hz, "esc_rate_hz": d.cfg.esc_rate_hz,
                "imu": f"vn100 {self.vn_output} {self.vn_rate_hz} Hz @ {self.vn_baud} baud (pty)",
                "imu_frame_to_board_rx": stat(lat_rx), "imu_frame_to_board_output": stat(lat_out),
                "parts": {"imu_frame_to_pwm_handed_to_driver": stat(cmd_part),
                          "driver_to_board_rx": stat(link_part)},
                "unmatched_commands": unmatched, "load_avg_1min": load}

    def _latency_external(self) -> dict:
        """IMU frame written -> the first monitor report showing the command computed from it
        (an external board: when it received the override is not known)."""
        t_write = {i: t for i, t, _ in self.vn.write_log}
        frame_t: dict[int, float] = {}
        for i, k in self.vn.frame_keys:
            if k is not None and k[0] == "t_ns" and i in t_write:
                frame_t[int(round(k[1] / 1000))] = t_write[i]
        outs: dict[tuple, list] = {}
        for t_o, o in (list(self.monitor.log) if self.monitor else ()):
            outs.setdefault(tuple(int(v) for v in o[:6]), []).append(t_o)
        neutral = tuple(int(round(v)) for v in self.daemon.neutral)
        lat, unmatched = [], 0
        for t_cmd, t_sensor, key in self._cmd_log:
            if key == neutral:
                continue
            tw = frame_t.get(int(round(t_sensor * 1e6)))
            lo = outs.get(key)
            if tw is None or not lo:
                unmatched += 1
                continue
            k = bisect.bisect_left(lo, t_cmd)
            if k < len(lo) and lo[k] - t_cmd < 0.5:
                lat.append(lo[k] - tw)
            else:
                unmatched += 1
        a = np.asarray(lat) * 1e3
        st = None if not lat else {"median_ms": round(float(np.median(a)), 2),
                                   "p99_ms": round(float(np.percentile(a, 99)), 2), "n": int(a.size)}
        return {"imu_frame_to_board_output_seen_by_monitor": st, "unmatched_commands": unmatched,
                "board": self.board_url, "monitor": self.monitor.stats() if self.monitor else None}

    def run(self) -> tuple[int, dict | None]:
        try:
            self.start_peers()
            self.make_daemon()
            if not self.quiet:
                print(self.describe(), file=sys.stderr, flush=True)
            code = self.fly()
            return code, self.metrics()
        finally:
            self.close()


def _jsonable(d):
    if isinstance(d, dict):
        return {str(k): _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, (np.floating, np.integer)):
        return d.item()
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, float) and not math.isfinite(d):
        return None
    return d if isinstance(d, (str, int, float, bool, type(None))) else str(d)


def vehicle_gains_path(controller: str):
    """The shipped gains for the real sensor/actuation path (liva_fsw/data/gains/vehicle/)."""
    from liva_fsw.core.config import data_path
    return data_path("gains", "vehicle", f"{controller}.toml")


def inprocess_metrics(controller: str, scenario: str, seed: int, duration_s: float,
                      gains_file: str | None = None) -> dict:
    """The same flight in ``liva-fsw sim`` (in-process, ideal timing), with the gains the SITL
    daemon flies (``gains_file``, default the vehicle gains of the controller)."""
    from liva_fsw.core.controllers import load_gains
    from liva_fsw.sim.runner import simulate
    from liva_fsw.sim.scenarios import load_scenario
    sc = load_scenario(scenario)
    r = simulate(sc, controller, seed=seed, duration_s=duration_s,
                 gains=load_gains(controller, gains_file or vehicle_gains_path(controller)), progress=False)
    return dict(r.metrics, status=r.status)


def bench(args) -> dict:
    """``liva-fsw bench sitl``: SITL tracking flights (30 s each; 10 s with --quick) at 1 kHz control
    with the hybrid (the daemon's default) and the PID controllers: IMU frame -> PWM at the board
    latency (median, p99) and each flight's metrics beside the in-process run of the same
    scenario, seed and controller.  Figures are printed, never asserted."""
    duration = 10.0 if getattr(args, "quick", False) else 30.0
    tmp = tempfile.mkdtemp(prefix="liva-sitl-bench-")
    keep = ("iae", "itae", "isci", "ivci")
    out = {"scenario": "tracking", "seed": 1, "duration_s": duration}
    for ctl in ("hybrid", "pid"):
        s = Sitl(controller=ctl, duration_s=duration, quiet=True, log_path=os.path.join(tmp, f"sitl-{ctl}.mcap"))
        code, met = s.run()
        lat = s.latency()
        ip = inprocess_metrics(ctl, "tracking", 1, duration)
        out[ctl] = {"exit_code": code, "stop_reason": s.daemon.stop_reason if s.daemon else None,
                    "neutral_confirmed": bool(s.daemon and s.daemon.neutral_confirmed),
                    "latency": lat,
                    "sitl": {k: met[k] for k in keep} if met else None,
                    "inprocess": {k: ip[k] for k in keep},
                    "loop": met["timing"] if met else None,
                    "failsafe_events": met["failsafe_events"] if met else None}
    return out
