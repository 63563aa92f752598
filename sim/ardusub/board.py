"""The simulated ArduSub board: its main loop, its MAVLink links, message dispatch, telemetry
streams and faults.

What it models is described in the package docstring (:mod:`liva_fsw.sim.ardusub`); the parts
live beside it: ``transports.py`` (UDP, TCP, pty), ``params.py`` (defaults, the float32 store,
the full list), ``servos.py`` (RC override, DO_SET_SERVO, passthrough), ``failsafes.py`` (GCS,
pilot input).
"""
from __future__ import annotations

import logging
import os
import random
import threading
import time
from collections import deque
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")
import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

# the driver's defaults: the twin's water and air are the ones the driver assumes
from liva_fsw.core.constants import (FRESH_WATER_DENSITY_KG_M3, STANDARD_ATMOSPHERE_PA,  # noqa: E402
                                     STANDARD_GRAVITY_M_S2)
from liva_fsw.core.rotations import quat_from_euler  # noqa: E402
from liva_fsw.sim.ardusub.failsafes import FS_GCS_TIMEOUT_S, Failsafes  # noqa: E402
from liva_fsw.sim.ardusub.params import ARDUSUB_PARAM_COUNT, NO_INDEX, ParamTable  # noqa: E402
from liva_fsw.sim.ardusub.servos import ServoChannels  # noqa: E402
from liva_fsw.sim.ardusub.transports import PtyTransport, TcpTransport, UdpTransport  # noqa: E402

log = logging.getLogger("liva_fsw.sim.ardusub")

MSG_ID_NAMES = {getattr(mavlink2, n): n[len("MAVLINK_MSG_ID_"):] for n in dir(mavlink2)
                if n.startswith("MAVLINK_MSG_ID_") and isinstance(getattr(mavlink2, n), int)}
# ArduSub 4.6.0-dev SITL, as measured: SCALED_PRESSURE2 with no external depth sensor
SITL_NO_DEPTH_SENSOR_HPA = -57617.0
SITL_BATTERY_V = 12.6
# what the measured SITL said when it booted (representative lines of ArduPilot's banner)
BOOT_BANNER = ("ArduSub V4.6.0-dev (5c4db770)", "SITL", "Frame: VECTORED", "IMU0: fast sampling 1.0kHz/1.0kHz",
               "RCOut: PWM:1-16")


class BoardLink:
    """One MAVLink link (channel) of the board, ArduPilot's ``GCS_MAVLINK``: a transport, its
    own parser and sequence numbers, the streams asked for on it (they belong to the link, not
    to a TCP connection: a client that reconnects gets them again; a reboot forgets them), the
    parameter list being sent on it, and whether a peer has been heard on it."""

    def __init__(self, board: "ArduSubBoard", transport, index: int):
        self.board = board
        self.transport = transport
        self.index = index
        self.mav = board._new_mav()
        self.intervals: dict[int, float] = {}       # msg id -> period [s]
        self._next_stream: dict[int, float] = {}
        self.param_queue: deque = deque()           # indices of a PARAM_REQUEST_LIST still to send
        self._param_t = 0.0
        self.active = False                         # a peer has been heard (or connected)
        self.hello_due: float | None = None         # the unrequested start-up messages
        self.rx_counts: dict[str, int] = {}
        self.tx_count = 0
        self.tx_dropped = 0

    @property
    def url(self) -> str:
        return self.transport.url

    def reset(self) -> None:
        """A reboot: the link's state is gone (streams, parser, list in progress)."""
        self.mav = self.board._new_mav()
        self.intervals.clear()
        self._next_stream.clear()
        self.param_queue.clear()
        self.active = False
        self.hello_due = None


class ArduSubBoard:
    """A simulated ArduSub board (see the package docstring for what it models and which
    option selects which behaviour)."""

    def __init__(self, transport=None, *, transports=(), vehicle_state: Callable[[float], dict] | None = None,
                 current_model=None, on_output: Callable[[float, np.ndarray], None] | None = None,
                 params: dict[str, float] | None = None, sysid: int = 1, compid: int = 1,
                 loop_rate_hz: float = 400.0, apply_rate_hz: float | None = None,
                 late_tick_prob: float = 0.02, late_tick_max_s: float = 0.008,
                 rc_receiver: Callable[[float], list[int]] | None = None,
                 thruster_outputs=(1, 2, 3, 4, 5, 6), battery_voltage_v: float = SITL_BATTERY_V,
                 water_density_kg_m3: float = FRESH_WATER_DENSITY_KG_M3, clock=time.monotonic,
                 seed: int = 1, pilot_input_failsafe: bool = False, fs_gcs_timeout_param: bool = False,
                 depth_sensor: bool = True, answer_new_peer: bool = False, stream_rate_excess: float = 0.035,
                 param_count: int = ARDUSUB_PARAM_COUNT, boot_messages: bool = True):
        self.vehicle_state = vehicle_state
        self.on_output = on_output
        self.sysid, self.compid = int(sysid), int(compid)
        self.loop_period = 1.0 / float(loop_rate_hz)
        self.apply_period = self.loop_period if apply_rate_hz is None else 1.0 / float(apply_rate_hz)
        self._apply_every_pass = self.apply_period <= self.loop_period
        self.late_tick_prob = float(late_tick_prob)
        self.late_tick_max_s = float(late_tick_max_s)
        self.rc_receiver = rc_receiver
        self.thruster_outputs = tuple(int(o) for o in thruster_outputs)
        self.battery_voltage_v = float(battery_voltage_v)
        self.water_density = float(water_density_kg_m3)
        self.clock = clock
        self.pilot_input_failsafe = bool(pilot_input_failsafe)
        self.depth_sensor = bool(depth_sensor)
        self.answer_new_peer = bool(answer_new_peer)
        self.stream_rate_excess = float(stream_rate_excess)
        self.boot_messages = bool(boot_messages)
        self._rng = random.Random(seed)
        self.params = ParamTable(params, fs_gcs_timeout=fs_gcs_timeout_param, count=param_count)
        self._current_model = self._make_current_model(current_model)
        self.drop_rate = 0.0
        self._silent = False
        self._reboot_until = None
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.links: list[BoardLink] = []
        for tr in ([transport] if transport is not None else []) + list(transports):
            self.links.append(BoardLink(self, tr, len(self.links)))
        # counters and records (read by tests and the benchmark)
        self.rx_counts: dict[str, int] = {}
        self.rejected_overrides = 0          # from a sysid other than SYSID_MYGCS
        self.cmd_counts: dict[int, int] = {}  # COMMAND_LONG by MAV_CMD
        self.override_log: deque = deque(maxlen=200000)   # (t_rx, sysid, fields tuple)
        self.output_log: deque = deque(maxlen=200000)     # (t, outputs tuple) at every change
        self.statustexts: list[tuple[float, str]] = []
        self.interval_requests: list[tuple[float, int, int, float]] = []   # (t, link, msg id, interval us)
        self.param_reads: list[tuple[float, str]] = []     # PARAM_REQUEST_READ by name
        self.param_lists: list[float] = []                 # PARAM_REQUEST_LIST
        self.heartbeat_log: deque = deque(maxlen=10000)    # (t, boot count) of each 1 Hz HEARTBEAT
        self.ignore_message_intervals = False              # fault: streams are asked for and never start
        self.tx_count = 0
        self.tx_dropped = 0
        self.boot_count = 0
        self.apply_ticks = 0
        self.loop_ticks = 0
        self.late_ticks = 0
        self.pass_log: deque = deque(maxlen=100000)       # when each main-loop pass ran
        self.errors = 0
        self._fn_cache = (None, None)
        self._reset_runtime()

    # -- construction helpers ------------------------------------------------------------------
    @classmethod
    def udp(cls, port: int = 0, **kw) -> "ArduSubBoard":
        return cls(UdpTransport(port), **kw)

    @classmethod
    def udp_to(cls, peer_port: int, **kw) -> "ArduSubBoard":
        """A board that sends to 127.0.0.1:peer_port (the driver listens: ``udpin:127.0.0.1:PORT``)."""
        return cls(UdpTransport(0, peer_port), **kw)

    @classmethod
    def tcp(cls, port: int = 0, **kw) -> "ArduSubBoard":
        """A board serving TCP on 127.0.0.1:port like SITL's SERIAL0 (driver url ``tcp:127.0.0.1:PORT``)."""
        return cls(TcpTransport(port), **kw)

    @classmethod
    def pty(cls, baud: int = 115200, **kw) -> "ArduSubBoard":
        return cls(PtyTransport(baud), **kw)

    def add_link(self, transport) -> BoardLink:
        """Another MAVLink link (SITL: SERIAL1 on tcp 5762, the UDP out to 14550...): a monitor's."""
        with self._lock:
            link = BoardLink(self, transport, len(self.links))
            self.links.append(link)
            return link

    def add_tcp(self, port: int = 0) -> BoardLink:
        return self.add_link(TcpTransport(port))

    def add_udp(self, port: int = 0) -> BoardLink:
        return self.add_link(UdpTransport(port))

    @property
    def transport(self):
        """The first link's transport."""
        return self.links[0].transport

    @property
    def url(self) -> str:
        """What to give the driver (the first link): ``udpout:127.0.0.1:PORT``, ``tcp:...`` or the pty path."""
        return self.links[0].url

    @property
    def intervals(self) -> dict[int, float]:
        """The first link's streams: msg id -> period [s]."""
        return self.links[0].intervals

    def _new_mav(self):
        mav = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        mav.robust_parsing = True
        return mav

    def _make_current_model(self, model):
        if callable(model):
            return model
        if model is None:
            from liva_fsw.core.config import data_path
            from liva_fsw.core.thruster import load_thruster_model
            tm = load_thruster_model(data_path("thrusters.toml"), ("T1", "T2", "T3", "T4", "T5", "T6"))
            tab = tm.tables[0]
            pwm_tab, cur_tab = np.asarray(tab.pwm_us, float), np.asarray(tab.current_a, float)
            # SITL's battery reads no current with the thrusters at neutral (measured): the
            # table's idle draw at 1500 us is not counted
            idle = float(np.interp(1500.0, pwm_tab, cur_tab))
        else:
            pwm_tab, cur_tab = (np.asarray(a, float) for a in model)
            idle = 0.0
        outs = [o - 1 for o in self.thruster_outputs]

        def table_model(servo_pwm_us: np.ndarray) -> float:
            p = servo_pwm_us[outs]
            live = p > 0
            return float(np.sum(np.maximum(np.interp(p[live], pwm_tab, cur_tab) - idle, 0.0)))
        return table_model

    def _reset_runtime(self) -> None:
        now = self.clock()
        self.boot_t = now
        self.servos = ServoChannels()      # RC inputs, overrides, outputs: runtime state, lost at a reboot
        self.armed = False
        self.failsafes = Failsafes(now, pilot_input_enabled=self.pilot_input_failsafe)
        self._next_tick = now
        self._next_apply = now
        self._next_hb = now
        self._next_fs50 = now
        self._next_fs3 = now
        self.consumed_mah = 0.0
        self._last_current_t = now
        self.boot_count += 1
        for link in self.links:
            link.reset()
        self._boot_banner_due = now + 0.05 if self.boot_messages else None

    # -- parameters (params.py) ------------------------------------------------------------------
    def param(self, name: str) -> float:
        return self.params.value(name)

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            self.params.set(name, value)

    def _functions(self) -> list[int]:
        ver, fns = self._fn_cache
        if ver != self.params.version:
            fns = [int(self.param(f"SERVO{n}_FUNCTION")) for n in range(1, 17)]
            self._fn_cache = (self.params.version, fns)
        return fns

    # -- state read by tests and tools (servos.py, failsafes.py) ---------------------------------
    @property
    def outputs(self) -> np.ndarray:
        """SERVO1..16 output PWM [us]; 0 = no pulse."""
        return self.servos.outputs

    @property
    def fs_gcs_active(self) -> bool:
        return self.failsafes.fs_gcs_active

    @property
    def fs_pilot_active(self) -> bool:
        return self.failsafes.fs_pilot_active

    # -- life cycle ------------------------------------------------------------------------------
    def start(self) -> "ArduSubBoard":
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="ardusub-board", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        for link in self.links:
            link.transport.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # -- faults ----------------------------------------------------------------------------------
    def silence(self, on: bool = True) -> None:
        """A pulled cable: the board neither sends nor hears anything (it keeps its outputs)."""
        self._silent = bool(on)

    def inject(self, data: bytes) -> None:
        """Line noise: raw bytes into the first link's output stream, between its frames."""
        with self._lock:
            self.transport.write(bytes(data), self.clock())

    def reboot(self, downtime_s: float = 1.0) -> None:
        """Gone for ``downtime_s`` (a TCP server stops listening and drops its client, as a
        restarting SITL does), then back with its parameters and nothing else."""
        with self._lock:
            self._reboot_until = self.clock() + float(downtime_s)
            self.servos.outputs = np.zeros(16)
            for link in self.links:
                link.transport.down()

    def drop_connections(self) -> None:
        """A network drop on the TCP links: the clients' connections are reset, the board stays up."""
        with self._lock:
            for link in self.links:
                drop = getattr(link.transport, "drop", None)
                if drop is not None:
                    drop()

    # -- main loop -------------------------------------------------------------------------------
    def _run(self) -> None:
        """The main loop at ``loop_rate_hz`` (ArduSub: 400 Hz): each pass reads what arrived on
        every link, runs the due tasks and sends what is due.  A pass can run late (the
        scheduler overran: ``late_tick_prob``/``late_tick_max_s``); a missed pass is not made up."""
        while not self._stop.is_set():
            now = self.clock()
            wait = self._next_tick - now
            if wait > 0:
                time.sleep(min(wait, 0.05))
                continue
            with self._lock:
                try:
                    self._tick(self.clock())
                except Exception:         # a twin bug: say so loudly, keep the board running
                    self.errors += 1
                    log.exception("simulated ArduSub board: main-loop pass failed")
            period = self.loop_period
            if self.late_tick_prob and self._rng.random() < self.late_tick_prob:
                period += self._rng.uniform(0.0, self.late_tick_max_s)
                self.late_ticks += 1
            self._next_tick += period
            if self._next_tick < self.clock() - self.loop_period:
                self._next_tick = self.clock()

    def _tick(self, now: float) -> None:
        if self._reboot_until is not None:
            if now < self._reboot_until:
                for link in self.links:          # the kernel still takes bytes; nobody reads them
                    try:
                        link.transport.read(now)
                    except OSError:
                        pass
                return
            self._reboot_until = None
            self._reset_runtime()
            for link in self.links:
                link.transport.up()
            return
        self.loop_ticks += 1
        self.pass_log.append(now)
        # the pass begins with the outputs (ArduSub's FAST_TASK motors_output): what the overrides
        # read in earlier passes set; then what arrived is read (GCS update_receive), then sent
        if self._apply_every_pass or now >= self._next_apply:
            self._apply(now)
            if not self._apply_every_pass:
                self._next_apply += self.apply_period
                if self._next_apply < now:
                    self._next_apply = now + self.apply_period
        for link in self.links:
            try:
                data = link.transport.read(now)
            except OSError:
                data = b""
            if link.transport.new_peer:
                link.transport.new_peer = False
                self._link_active(link, now)
                if self.answer_new_peer:
                    self._send_heartbeat(link, now)
            if data and not self._silent:
                self._receive(link, data, now)
        self._periodic(now)
        for link in self.links:
            link.transport.flush(now)

    def _link_active(self, link: BoardLink, now: float) -> None:
        if not link.active:
            link.active = True
            link.hello_due = now + 0.5 if self.boot_messages else None

    def _receive(self, link: BoardLink, data: bytes, now: float) -> None:
        try:
            msgs = link.mav.parse_buffer(data) or []
        except Exception:
            msgs = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            if self.drop_rate and self._rng.random() < self.drop_rate:
                continue
            self._link_active(link, now)
            name = m.get_type()
            self.rx_counts[name] = self.rx_counts.get(name, 0) + 1
            link.rx_counts[name] = link.rx_counts.get(name, 0) + 1
            if name == "HEARTBEAT":
                self._forward(link, m, now)     # MAVLink routing: a broadcast goes to the other links
            handler = getattr(self, f"_on_{name}", None)
            if handler is not None:
                handler(link, m, now)

    def _forward(self, src: BoardLink, m, now: float) -> None:
        buf = m.get_msgbuf()
        for link in self.links:
            if link is not src and link.active and not self._silent:
                link.transport.write(bytes(buf), now)

    def _send(self, link: BoardLink, msg, now: float, stream: bool = False) -> bool:
        if self._silent or self._reboot_until is not None or not link.transport.connected:
            return False
        if stream and not link.transport.stream_ok(now):
            return False    # like ArduPilot: a stream message waits for its next slot when the UART is busy
        if self.drop_rate and self._rng.random() < self.drop_rate:
            self.tx_dropped += 1
            link.tx_dropped += 1
            return False
        buf = msg.pack(link.mav)
        if link.transport.write(buf, now):
            self.tx_count += 1
            link.tx_count += 1
            return True
        self.tx_dropped += 1
        link.tx_dropped += 1
        return False

    def _send_all(self, msg_fn, now: float) -> None:
        """Send to every link (ArduPilot's gcs().send_text, send_parameter_value: all channels)."""
        for link in self.links:
            self._send(link, msg_fn(link), now)

    def _gcs_sysid(self) -> int:
        return int(self.param("SYSID_MYGCS"))

    def _addressed(self, m) -> bool:
        ts = getattr(m, "target_system", 0)
        return ts in (0, self.sysid)

    # -- message handlers ------------------------------------------------------------------------
    def _on_HEARTBEAT(self, link, m, now):
        if m.get_srcSystem() == self._gcs_sysid():
            self.failsafes.gcs_heard(now)

    def _on_RC_CHANNELS_OVERRIDE(self, link, m, now):
        if m.get_srcSystem() != self._gcs_sysid():
            self.rejected_overrides += 1
            return
        if not self._addressed(m):
            return
        fields = [getattr(m, f"chan{i}_raw", 0) for i in range(1, 19)]
        if m.get_msgbuf()[:1] == b"\xfe":
            fields[8:] = [0] * 10        # a MAVLink 1 frame has no extension fields: ch9-18 do not exist
        self.override_log.append((now, m.get_srcSystem(), tuple(fields)))
        self.servos.rc_override(fields, now)
        self.failsafes.gcs_heard(now)        # each override counts as a GCS heartbeat
        self.failsafes.pilot_input(now)      # and as pilot input

    def _on_PARAM_SET(self, link, m, now):
        if not self._addressed(m):
            return
        name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id
        if self.params.set_from_gcs(name, m.param_value):
            # the new value goes to every link (a second GCS sees the change)
            self._send_all(lambda lk: self.params.value_message(lk.mav, name), now)

    def _on_PARAM_REQUEST_READ(self, link, m, now):
        if not self._addressed(m):
            return
        name = m.param_id.rstrip("\x00")
        if m.param_index >= 0 and not name:
            if m.param_index < len(self.params):
                nm = self.params.names[m.param_index]
                self._send(link, self.params.value_message(link.mav, nm, m.param_index), now)
            return
        self.param_reads.append((now, name))
        if name in self.params:              # a read by name: index 65535, the full count
            self._send(link, self.params.value_message(link.mav, name, NO_INDEX), now)

    def _on_PARAM_REQUEST_LIST(self, link, m, now):
        if not self._addressed(m):
            return
        self.param_lists.append(now)
        for text in BOOT_BANNER:               # ArduPilot sends its banner with the list
            self._send(link, link.mav.statustext_encode(mavlink2.MAV_SEVERITY_INFO, text.encode()[:50]), now)
        link.param_queue = deque(range(len(self.params)))
        link._param_t = now

    def _on_COMMAND_LONG(self, link, m, now):
        if not self._addressed(m):
            return
        cmd = m.command
        self.cmd_counts[cmd] = self.cmd_counts.get(cmd, 0) + 1
        res = mavlink2.MAV_RESULT_UNSUPPORTED
        after = None
        if cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_interval(link, int(m.param1), m.param2, now)
        elif cmd == mavlink2.MAV_CMD_DO_SET_SERVO:
            res, text = self.servos.set_servo(int(m.param1), m.param2, lambda n: self._functions()[n - 1])
            if text:
                self._statustext(now, mavlink2.MAV_SEVERITY_INFO, text)
        elif cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = m.param1 >= 0.5
            res = mavlink2.MAV_RESULT_ACCEPTED
        elif cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(m.param1)
            if msg_id == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                res, after = mavlink2.MAV_RESULT_ACCEPTED, self._send_autopilot_version
            elif msg_id in self._STREAMS:
                res, after = mavlink2.MAV_RESULT_ACCEPTED, (lambda lk, t, f=self._STREAMS[msg_id]: f(self, lk, t))
            else:
                res = mavlink2.MAV_RESULT_DENIED
        elif cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            res, after = mavlink2.MAV_RESULT_ACCEPTED, self._send_autopilot_version
        elif cmd == mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and int(m.param1) == 1:
            self._send(link, link.mav.command_ack_encode(cmd, mavlink2.MAV_RESULT_ACCEPTED), now)
            self.reboot(1.0)
            return
        self._send(link, link.mav.command_ack_encode(cmd, res), now)
        if after is not None:
            after(link, now)

    def _set_interval(self, link: BoardLink, msg_id: int, interval_us: float, now: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL as ArduPilot handles it: -1 stops, 0 = the default rate
        (none here: stops), < 1 ms -> 1 ms, else whole milliseconds; capped at 0.8 of the main
        loop rate (400 Hz -> 3 ms: 333 Hz); an id without an ap_message is denied, with a
        STATUSTEXT.  Below the cap the measured SITL ran its streams 3.5 % faster than asked
        (207 Hz for 200 Hz): ``stream_rate_excess``."""
        self.interval_requests.append((now, link.index, msg_id, float(interval_us)))
        if self.ignore_message_intervals:
            return mavlink2.MAV_RESULT_ACCEPTED
        if msg_id not in self._STREAMS:
            self._statustext(now, mavlink2.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({msg_id})",
                             link=link)
            return mavlink2.MAV_RESULT_DENIED
        if interval_us <= 0:
            link.intervals.pop(msg_id, None)
            link._next_stream.pop(msg_id, None)
            return mavlink2.MAV_RESULT_ACCEPTED
        interval_ms = 1 if interval_us < 1000 else min(int(interval_us // 1000), 60000)
        loop_us = self.loop_period * 1e6
        if interval_ms * 800 < loop_us:
            period = int(loop_us / 800) / 1000.0                # the cap: 3 ms at 400 Hz
        else:
            period = interval_ms / 1000.0 / (1.0 + self.stream_rate_excess)
        link.intervals[msg_id] = period
        link._next_stream[msg_id] = now
        return mavlink2.MAV_RESULT_ACCEPTED

    # -- periodic work ---------------------------------------------------------------------------
    def _periodic(self, now: float) -> None:
        if now >= self._next_hb:
            self._next_hb += 1.0
            if self._next_hb < now:
                self._next_hb = now + 1.0
            self.heartbeat_log.append((now, self.boot_count))
            for link in self.links:
                self._send_heartbeat(link, now)
        if now >= self._next_fs50:                 # Sub::fifty_hz_loop
            self._next_fs50 += 0.02
            if self._next_fs50 < now:
                self._next_fs50 = now + 0.02
            self._pilot_input_failsafe(now)
        if now >= self._next_fs3:                  # Sub::three_hz_loop
            self._next_fs3 = now + 1.0 / 3.0
            self._gcs_failsafe(now)
        if self._boot_banner_due is not None and now >= self._boot_banner_due:
            self._boot_banner_due = None
            for text in BOOT_BANNER:
                self._statustext(now, mavlink2.MAV_SEVERITY_INFO, text)
        for link in self.links:
            if link.hello_due is not None and now >= link.hello_due:
                link.hello_due = None
                self._hello(link, now)
            for msg_id, t_next in list(link._next_stream.items()):
                if now >= t_next:
                    period = link.intervals[msg_id]
                    nxt = t_next + period
                    link._next_stream[msg_id] = nxt if nxt >= now else now + period   # no catching up
                    self._STREAMS[msg_id](self, link, now)
            if link.param_queue:
                self._send_params(link, now)

    def _send_params(self, link: BoardLink, now: float) -> None:
        """GCS_MAVLINK::queued_param_send: at most 30 % of the link's bandwidth, at least one
        parameter per main-loop pass, at most five without flow control, and none while the
        transmit buffer is busy."""
        bw = link.transport.bytes_per_s if getattr(link.transport, "bytes_per_s", None) else 5760.0
        dt = max(0.0, now - link._param_t)
        link._param_t = now
        n = min(5, max(1, int(0.3 * bw * dt / 37)))
        while n and link.param_queue and link.transport.stream_ok(now):
            i = link.param_queue.popleft()
            self._send(link, self.params.value_message(link.mav, self.params.names[i], i), now)
            n -= 1

    def _hello(self, link: BoardLink, now: float) -> None:
        """What the measured SITL sent unrequested to a new GCS: a PARAM_VALUE, TIMESYNC,
        GPS_GLOBAL_ORIGIN and HOME_POSITION."""
        if "STAT_BOOTCNT" in self.params:
            self._send(link, self.params.value_message(link.mav, "STAT_BOOTCNT"), now)
        self._send(link, link.mav.timesync_encode(0, int(now * 1e9)), now)
        lat, lon, alt = 339_000_000 // 10, -1_184_000_000 // 10, 0
        usec = int((now - self.boot_t) * 1e6)          # ArduPilot stamps them in micros since boot
        self._send(link, link.mav.gps_global_origin_encode(lat, lon, alt, usec), now)
        self._send(link, link.mav.home_position_encode(lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                       0.0, 0.0, 0.0, usec), now)

    def _send_heartbeat(self, link: BoardLink, now: float) -> None:
        # ArduSub's base_mode: STABILIZE_ENABLED | MANUAL_INPUT_ENABLED | CUSTOM_MODE_ENABLED (81)
        base = (mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED |
                mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        self._send(link, link.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_SUBMARINE, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 19,
            mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY), now)

    def _send_autopilot_version(self, link: BoardLink, now: float) -> None:
        caps = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT |
                mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT |
                mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        sw = (4 << 24) | (6 << 16) | (0 << 8) | mavlink2.FIRMWARE_VERSION_TYPE_DEV      # 4.6.0-dev
        git = list(b"5c4db770" if "FS_GCS_TIMEOUT" not in self.params else b"fa11c0de")   # another build
        self._send(link, link.mav.autopilot_version_encode(caps, sw, 0, 0, 0, git, [0] * 8, [0] * 8,
                                                           0, 0, 0, [0] * 18), now)

    def _statustext(self, now, severity, text, link: BoardLink | None = None):
        self.statustexts.append((now, text))
        enc = text.encode()[:50]
        if link is not None:
            self._send(link, link.mav.statustext_encode(severity, enc), now)
        else:
            self._send_all(lambda lk: lk.mav.statustext_encode(severity, enc), now)

    def _gcs_failsafe(self, now):
        # Sub::failsafe_gcs_check(): warns every 30 s once the GCS is lost; acts only when armed,
        # and disarming leaves passthrough alone
        gcs = int(self.param("FS_GCS_ENABLE"))
        timeout = self.param("FS_GCS_TIMEOUT") if "FS_GCS_TIMEOUT" in self.params else FS_GCS_TIMEOUT_S
        warn, act = self.failsafes.gcs_check(now, gcs, timeout, self.armed)
        if warn:
            self._statustext(now, mavlink2.MAV_SEVERITY_WARNING, f"MYGCS: {self._gcs_sysid()}, heartbeat lost")
        if act and gcs == 2:
            self.armed = False

    def _pilot_input_failsafe(self, now):
        # Sub::failsafe_pilot_input_check(), first thing in Sub::fifty_hz_loop() (real boards only)
        fs = int(self.param("FS_PILOT_INPUT"))
        if self.failsafes.pilot_input_check(now, fs, self.param("FS_PILOT_TIMEOUT")):
            self._statustext(now, mavlink2.MAV_SEVERITY_CRITICAL, "Lost manual control")
            self.servos.neutral_controls(now)      # Sub::set_neutral_controls()
            if fs == 2:
                self.armed = False

    def _apply(self, now):
        """The outputs: the RC input update (only when there is new input or a receiver), then
        SRV_Channels::output_ch_all(); ArduSub 4.6 does it every main-loop pass (``apply_rate_hz``
        None), older firmware in its 50 Hz loop."""
        self.apply_ticks += 1
        rx = self.rc_receiver(now) if self.rc_receiver is not None else None
        new = self.servos.tick(now, rx, self.param, self._functions())
        if not np.array_equal(new, self.servos.outputs):
            self.output_log.append((now, tuple(int(v) for v in new)))
        self.servos.outputs = new
        dt = now - self._last_current_t
        self._last_current_t = now
        self.consumed_mah += self.current_a() * dt / 3.6
        if self.on_output is not None:
            self.on_output(now, new.copy())

    def current_a(self) -> float:
        return float(self._current_model(self.outputs))

    def _state(self, now):
        st = self.vehicle_state(now) if self.vehicle_state is not None else {}
        euler = np.asarray(st.get("euler", (0.0, 0.0, 0.0)), float)
        rates = np.asarray(st.get("rates", (0.0, 0.0, 0.0)), float)
        return euler, rates, float(st.get("depth_m", 0.0))

    def _boot_ms(self, now):
        return int((now - self.boot_t) * 1000) & 0xFFFFFFFF

    # streams, keyed by message id
    def _s_servo_output_raw(self, link, now):
        o = [int(v) for v in self.outputs]
        self._send(link, link.mav.servo_output_raw_encode(int((now - self.boot_t) * 1e6) & 0xFFFFFFFF, 0, *o),
                   now, stream=True)

    def _s_rc_channels(self, link, now):
        ch = [int(v) for v in self.servos.radio_in[:18]]
        self._send(link, link.mav.rc_channels_encode(self._boot_ms(now), 16, *ch, 255), now, stream=True)

    def _s_sys_status(self, link, now):
        sensors = 0
        self._send(link, link.mav.sys_status_encode(sensors, sensors, sensors, 100, int(self.battery_voltage_v * 1000),
                                                    int(round(self.current_a() * 100)), 100, 0, 0, 0, 0, 0, 0),
                   now, stream=True)

    def _s_battery_status(self, link, now):
        cells = [int(self.battery_voltage_v * 1000)] + [65535] * 9
        self._send(link, link.mav.battery_status_encode(0, mavlink2.MAV_BATTERY_FUNCTION_UNKNOWN,
                                                        mavlink2.MAV_BATTERY_TYPE_UNKNOWN, 32767, cells,
                                                        int(round(self.current_a() * 100)), int(self.consumed_mah),
                                                        -1, 100), now, stream=True)

    def _s_attitude(self, link, now):
        e, r, _ = self._state(now)
        self._send(link, link.mav.attitude_encode(self._boot_ms(now), *map(float, e), *map(float, r)), now,
                   stream=True)

    def _s_attitude_quaternion(self, link, now):
        e, r, _ = self._state(now)
        q = map(float, quat_from_euler(e))                  # MAVLink: q1 = w (scalar first)
        self._send(link, link.mav.attitude_quaternion_encode(self._boot_ms(now), *q, *map(float, r)), now,
                   stream=True)

    def _s_scaled_pressure(self, link, now):
        self._send(link, link.mav.scaled_pressure_encode(self._boot_ms(now), STANDARD_ATMOSPHERE_PA / 100 + 10.0,
                                                         0.0, 2500), now, stream=True)

    def _s_scaled_pressure2(self, link, now):
        if self.depth_sensor:
            _, _, depth = self._state(now)
            hpa = (STANDARD_ATMOSPHERE_PA + self.water_density * STANDARD_GRAVITY_M_S2 * depth) / 100.0
        else:
            hpa = SITL_NO_DEPTH_SENSOR_HPA         # what the measured SITL reported without one
        self._send(link, link.mav.scaled_pressure2_encode(self._boot_ms(now), hpa, 0.0, 1500), now, stream=True)

    def _s_heartbeat(self, link, now):
        self._send_heartbeat(link, now)

    _STREAMS = {
        mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: _s_servo_output_raw,
        mavlink2.MAVLINK_MSG_ID_RC_CHANNELS: _s_rc_channels,
        mavlink2.MAVLINK_MSG_ID_SYS_STATUS: _s_sys_status,
        mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS: _s_battery_status,
        mavlink2.MAVLINK_MSG_ID_ATTITUDE: _s_attitude,
        mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _s_attitude_quaternion,
        mavlink2.MAVLINK_MSG_ID_SCALED_PRESSURE: _s_scaled_pressure,
        mavlink2.MAVLINK_MSG_ID_SCALED_PRESSURE2: _s_scaled_pressure2,
        mavlink2.MAVLINK_MSG_ID_HEARTBEAT: _s_heartbeat,
    }


def main(argv=None) -> int:
    """``python -m liva_fsw.sim.ardusub``: run a board for your own tools."""
    import argparse
    ap = argparse.ArgumentParser(prog="python -m liva_fsw.sim.ardusub",
                                 description="A simulated ArduSub autopilot board that speaks real MAVLink 2 "
                                             "over TCP (like SITL's SERIAL0), UDP or a pty (serial).")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--tcp", type=int, default=None, metavar="PORT", help="serve TCP on 127.0.0.1:PORT (SITL: 5760)")
    g.add_argument("--udp", type=int, default=None, metavar="PORT", help="UDP port on 127.0.0.1 (default 14555)")
    g.add_argument("--pty", type=int, default=None, metavar="BAUD", help="serve a pty at this baud rate instead")
    ap.add_argument("--monitor-tcp", type=int, default=None, metavar="PORT",
                    help="a second link on TCP 127.0.0.1:PORT (SITL's SERIAL1 is 5762), e.g. for a monitor")
    ap.add_argument("--pilot-failsafe", action="store_true",
                    help="model a real board's pilot-input failsafe (SITL compiles it out)")
    a = ap.parse_args(argv)
    kw = {"pilot_input_failsafe": a.pilot_failsafe}
    if a.pty:
        board = ArduSubBoard.pty(a.pty, **kw)
    elif a.tcp is not None:
        board = ArduSubBoard.tcp(a.tcp, **kw)
    else:
        board = ArduSubBoard.udp(a.udp if a.udp is not None else 14555, **kw)
    if a.monitor_tcp is not None:
        board.add_tcp(a.monitor_tcp)
    for link in board.links:
        print(f"simulated ArduSub board: link {link.index}: connect to {link.url}", flush=True)
    with board:
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0
