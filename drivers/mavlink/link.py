"""The MAVLink connection to one board, shared by the drivers that name the same url.

:class:`MavLink` owns the connection (``transport.py``: serial, UDP, TCP; pymavlink is the
codec only), an I/O thread that (re)connects, stamps and dispatches every message from the
board, and a service thread that sends our 1 Hz HEARTBEAT, keeps the requested streams flowing
and runs the drivers' service hooks.  It detects
the board (the first autopilot HEARTBEAT), judges the link's health and notices a reboot (a boot
time going backwards).  :func:`acquire_link` / :func:`release_link` share one connection per
(url, our system id) between the thruster output and the attitude source.
"""
from __future__ import annotations

import logging
import math
import select
import threading
import time
from typing import Callable

from liva_fsw.core.config import Section
from liva_fsw.core.ports import DriverError
from liva_fsw.drivers.mavlink.budget import UART_BITS_PER_BYTE, is_serial_url
from liva_fsw.drivers.mavlink.params import ParamClient
from liva_fsw.drivers.mavlink.transport import Transport, open_transport
from liva_fsw.drivers.mavlink.wire import MSG_IDS, mavlink

log = logging.getLogger("liva_fsw.drivers.mavlink")

READER_SLACK_S = 0.05          # the I/O thread looks for data at least every 20 ms

# messages whose time_usec counts from the board's boot (ArduPilot: AP_HAL::micros64())
BOOT_USEC_MESSAGES = ("SERVO_OUTPUT_RAW", "GPS_GLOBAL_ORIGIN", "HOME_POSITION")


class MavLink:
    """One MAVLink connection to one board: heartbeats both ways, board identity, link health,
    message dispatch, stream requests; parameter access through :attr:`params`.  Owns an I/O
    thread (connects, reads, dispatches) and a service thread (our HEARTBEAT, streams, the
    drivers' service hooks); :meth:`send` never blocks (``transport.py``).

    ``deadline_gate``: the control loop's (``Driver.set_deadline_gate``, handed on by the thruster
    driver); the I/O thread waits on it after stamping what it read and before parsing it."""

    deadline_gate = None

    def __init__(self, url: str, baud: int, *, sysid: int, compid: int, clock,
                 link_timeout_s: float, heartbeat_timeout_s: float, target_system: int | None = None):
        self.url, self.baud = url, int(baud)
        self.sysid, self.compid = int(sysid), int(compid)
        self.clock = clock
        self.link_timeout_s = float(link_timeout_s)
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.want_target = target_system
        self.serial = is_serial_url(url)
        self.bytes_per_s = self.baud / UART_BITS_PER_BYTE if self.serial else None
        if getattr(mavlink, "WIRE_PROTOCOL_VERSION", "1.0") != "2.0":
            raise DriverError("mavlink: pymavlink is speaking MAVLink 1; set MAVLINK20=1 before importing it")
        try:
            self.transport: Transport = open_transport(url, self.baud)
        except (OSError, ValueError) as exc:   # a serial device that is not there, a malformed URL
            raise DriverError(f"mavlink: cannot open {url!r} (baud {baud}): {exc}") from exc
        self.mav = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self.mav.robust_parsing = True
        self.target_system: int | None = None
        self.target_component: int | None = None
        self.last_rx_t: float | None = None
        self.last_hb_t: float | None = None
        self._up_t = -math.inf                # the transport's last (re)connection [link clock]
        self._streams_since: float | None = None   # a requested stream has flowed since then
        self._last_stream_t: float | None = None
        self._streams_since_hb = 0                # stream messages since the last HEARTBEAT
        self._io_t: float | None = None           # when the I/O thread last looked for data
        self._boot_ms: dict[str, int] = {}
        # a serial line or TCP keeps order: any step back is a reboot; UDP may reorder a little
        self._reorder_ms = 0 if (self.serial or url.startswith("tcp")) else 100
        self.reboots = 0
        self.reconnects = 0
        self.transport_losses = 0
        self.stream_restarts = 0
        self.rx_count = 0
        self.rx_by_type: dict[str, int] = {}
        self.tx_count = 0
        self.tx_errors = 0
        self.tx_bytes = 0
        self._tx_lock = threading.Lock()
        self._streams_lock = threading.Lock()
        self._subs: dict[str, list[Callable]] = {}
        self._reboot_subs: list[Callable] = []
        self._service_hooks: list[Callable] = []
        self._acks: dict[int, tuple[int, float]] = {}
        self.streams_hz: dict[str, float] = {}
        self._stream_seen: dict[str, float] = {}
        self._stream_req_t: dict[str, float] = {}
        self._stream_backoff: dict[str, float] = {}
        self._max_backoff_s = 8.0 if self.serial else 2.0
        self._next_hb = 0.0
        self._stop = threading.Event()
        self._rx_thread = threading.Thread(target=self._rx_loop, name=f"mavlink-io {url}", daemon=True)
        self._svc_thread = threading.Thread(target=self._svc_loop, name=f"mavlink-svc {url}", daemon=True)
        self.refs = 0
        self.params = ParamClient(self)    # PARAM_VALUE replies, before the I/O thread runs
        self._rx_thread.start()
        self._svc_thread.start()

    # -- health ----------------------------------------------------------------------------------
    def ok_live(self, now: float | None = None) -> bool:
        """:meth:`ok` judged on what the I/O thread could have read: when it has not run for a
        while (the whole process stalled: a GC pass, the physics catching up, a loaded machine)
        the messages waiting in the socket are not missing, only unread."""
        now = self.clock() if now is None else now
        io = self._io_t
        if io is not None and now - io > READER_SLACK_S:
            now = io + READER_SLACK_S
        return self.ok(now)

    def ok(self, now: float | None = None) -> bool:
        """The board is there: the connection is up, a HEARTBEAT came within
        ``heartbeat_timeout_s`` (since the last reconnection), and -- once a requested stream
        flows -- something came within ``link_timeout_s``.  Until the streams flow again after
        a (re)connect or a reboot (only the 1 Hz HEARTBEAT arrives meanwhile) the heartbeats
        alone judge the link, so it does not flap while the streams are being re-requested."""
        if now is None:
            return self.ok_live()
        if self.target_system is None or self.last_rx_t is None or self.last_hb_t is None:
            return False
        if not self.transport.up or self.last_hb_t < self._up_t:
            return False
        if now - self.last_hb_t >= self.heartbeat_timeout_s:
            return False
        if self._streams_since is None:
            return True
        return now - self.last_rx_t < self.link_timeout_s

    def down_reason(self, now: float | None = None) -> str:
        now = self.clock() if now is None else now
        if not self.transport.up:
            return f"connection down ({self.transport.last_error or 'not connected'})"
        if self.last_rx_t is None:
            return "nothing received from the board"
        return f"no message for {now - self.last_rx_t:.2f} s"

    def wait_board(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.target_system is not None and self.ok():
                return
            time.sleep(0.01)
        why = f"; {self.transport.kind} link: {self.transport.last_error}" if self.transport.last_error else ""
        raise DriverError(f"mavlink: no heartbeat from an autopilot on {self.url!r} within {timeout_s:g} s"
                          f"{why} (check the cable/port, the baud rate {self.baud}, and that the board sends MAVLink)")

    # -- tx --------------------------------------------------------------------------------------
    def send(self, msg) -> bool:
        """Pack and hand ``msg`` to the transport; never blocks.  False when it did not go out
        (link down, buffer full): counted in ``tx_errors``."""
        with self._tx_lock:
            try:
                buf = msg.pack(self.mav, force_mavlink1=False)
            except Exception as exc:   # a field out of range: a bug, never let it reach the control loop
                self.tx_errors += 1
                log.error("mavlink: cannot pack %s: %s", msg.get_type(), exc)
                return False
            self.mav.seq = (self.mav.seq + 1) % 256
            ok = self.transport.write(buf)
        if ok:
            self.tx_count += 1
            self.tx_bytes += len(buf)
            return True
        self.tx_errors += 1
        if self.tx_errors in (1, 10, 100) or self.tx_errors % 1000 == 0:
            log.warning("mavlink: %d message(s) to %s not sent (%s)", self.tx_errors, self.url,
                        "link down" if not self.transport.up else "link busy")
        return False

    def send_heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                    mavlink.MAV_STATE_ACTIVE, 3))

    def command_long(self, command: int, *params: float) -> bool:
        p = list(params) + [0.0] * (7 - len(params))
        return self.send(mavlink.MAVLink_command_long_message(self.target_system or 0, self.target_component or 0,
                                                              command, 0, *p))

    def request_message(self, name: str, timeout_s: float | None = None):
        """The board's reply to MAV_CMD_REQUEST_MESSAGE for ``name`` (the message), or None.
        AUTOPILOT_VERSION falls back to MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (older firmware)."""
        timeout_s = self.reply_timeout_s() if timeout_s is None else timeout_s
        got: list = []
        ev = threading.Event()

        def on(m, _t):
            got.append(m)
            ev.set()
        self.subscribe(name, on)
        try:
            tries = [(mavlink.MAV_CMD_REQUEST_MESSAGE, float(getattr(mavlink, f"MAVLINK_MSG_ID_{name}")))]
            if name == "AUTOPILOT_VERSION":
                tries.append((mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0))
            for cmd, p1 in tries + tries:
                self.command_long(cmd, p1)
                if ev.wait(timeout_s):
                    return got[0]
            return None
        finally:
            self.remove(on)

    # -- streams ---------------------------------------------------------------------------------
    def request_stream(self, name: str, rate_hz: float) -> None:
        """Ask for ``name`` at ``rate_hz`` (MAV_CMD_SET_MESSAGE_INTERVAL); repeated until it flows."""
        with self._streams_lock:
            self.streams_hz[name] = max(float(rate_hz), self.streams_hz.get(name, 0.0))
            self._stream_req_t.pop(name, None)
        self._service_streams(self.clock())

    def set_stream(self, name: str, rate_hz: float) -> None:
        """Ask for ``name`` at exactly ``rate_hz`` from now on (replaces an earlier request)."""
        with self._streams_lock:
            self.streams_hz[name] = float(rate_hz)
            self._stream_req_t.pop(name, None)
            self._stream_seen.pop(name, None)
        self._service_streams(self.clock())

    def _restart_streams(self, t: float, why: str) -> None:
        """Streams are gone (a reconnection, a reboot, streams stopped while heartbeats come):
        judge by heartbeats until they flow again, and ask for every one of them now."""
        with self._streams_lock:
            self._streams_since = None
            self._stream_seen.clear()
            self._stream_req_t.clear()
            self._stream_backoff.clear()
        self.stream_restarts += 1
        log.info("mavlink: %s: requesting the streams again (%s)", self.url, why)
        self._service_streams(t)

    def _service_streams(self, now: float) -> None:
        if self.target_system is None:
            return
        with self._streams_lock:
            due = []
            for name, hz in self.streams_hz.items():
                seen = self._stream_seen.get(name)
                if seen is not None and now - seen < 3.0 / hz + 0.5:
                    self._stream_backoff[name] = 1.0
                    continue
                # re-request a missing stream with back-off (1, 2, 4, 8 s on a serial line, up to 2 s
                # otherwise): on a slow, busy line the requests must not eat the capacity the stream needs
                last_req = self._stream_req_t.get(name)
                backoff = self._stream_backoff.get(name, 1.0)
                if last_req is None or now - last_req > backoff or now < last_req:
                    if last_req is not None:
                        self._stream_backoff[name] = min(2 * backoff, self._max_backoff_s)
                    self._stream_req_t[name] = now
                    due.append((name, hz))
        for name, hz in due:
            self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, MSG_IDS[name], 1e6 / hz)

    # -- replies ---------------------------------------------------------------------------------
    def reply_timeout_s(self) -> float:
        """How long to wait for a reply: 0.5 s plus four times the line time of 256 bytes."""
        return 0.5 + (4 * 256 / self.bytes_per_s if self.bytes_per_s else 0.0)

    def subscribe(self, msg_type: str, fn: Callable) -> None:
        self._subs.setdefault(msg_type, []).append(fn)

    def on_reboot(self, fn: Callable) -> None:
        self._reboot_subs.append(fn)

    def add_service(self, fn: Callable) -> None:
        self._service_hooks.append(fn)

    def remove(self, fn: Callable) -> None:
        for lst in [*self._subs.values(), self._reboot_subs, self._service_hooks]:
            while fn in lst:
                lst.remove(fn)

    # -- threads ---------------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        """The I/O thread: the only one that (re)connects, and the only reader."""
        tr = self.transport
        while not self._stop.is_set():
            self._io_t = self.clock()
            try:
                tr.poll()                  # (re)connect when due; may wait here, never elsewhere
            except Exception as exc:
                log.debug("mavlink: %s: connect attempt failed: %s", self.url, exc)
            self._transport_events()
            fd = tr.fileno()
            if fd is None:
                self._stop.wait(0.01)
                continue
            try:
                r, w, _ = select.select([fd], [fd] if tr.wants_write() else [], [], 0.02)
            except (OSError, ValueError):  # the fd was closed by a failed write on another thread
                continue
            if w:
                tr.flush()
            if not r:
                continue
            data = tr.read()
            if not data:
                continue
            t = self.clock()               # stamp at reception
            gate = self.deadline_gate
            if gate is not None:           # then out of the control loop's way (gate.py)
                gate.wait()
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception as exc:       # pymavlink raises on some malformed input
                log.debug("mavlink: %s: parse error: %s", self.url, exc)
                msgs = []
            for m in msgs:
                try:
                    self._dispatch(m, t)
                except Exception:          # a handler bug must not kill the link
                    log.exception("mavlink: handling %s failed", m.get_type())

    def _transport_events(self) -> None:
        ev = self.transport.events
        while ev:
            kind, _, detail = ev.popleft()
            t = self.clock()
            if kind == "up":
                self._up_t = t
                if self.transport.connects > 1:
                    self.reconnects += 1
                    log.warning("mavlink: %s reconnected (%s)", self.url, detail)
                self.send_heartbeat()      # let the board hear its GCS at once
                self._restart_streams(t, "connection (re)established")
            else:
                self.transport_losses += 1
                log.error("mavlink: connection to %s lost (%s); reconnecting", self.url, detail)

    def _dispatch(self, m, t: float) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            return
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        first = False
        if mtype == "HEARTBEAT" and self.target_system is None:
            if m.autopilot != mavlink.MAV_AUTOPILOT_INVALID and m.type != mavlink.MAV_TYPE_GCS and \
                    (self.want_target is None or src == self.want_target):
                self.target_system, self.target_component = src, comp
                first = True
                log.info("mavlink: board on %s is system %d component %d (type %d, autopilot %d)",
                         self.url, src, comp, m.type, m.autopilot)
        if src != self.target_system or comp != self.target_component:
            return
        self.rx_count += 1
        self.rx_by_type[mtype] = self.rx_by_type.get(mtype, 0) + 1
        self.last_rx_t = t
        if mtype == "HEARTBEAT":
            self.last_hb_t = t
            if first:
                self._service_streams(t)
            elif self._streams_since is not None and self._streams_since_hb == 0 and not self.params.listing:
                # (not while the board sends its parameter list: on a slow line the list may fill
                # it and delay the streams past a heartbeat; that is not a reboot)
                # heartbeats but no streams: the board forgot them (a reboot shorter than the link
                # timeout, before any message with a boot time says so) or another GCS reset them;
                # either way nothing reports the outputs any more
                for fn in list(self._reboot_subs):
                    fn(t, "the board is alive but its streams stopped (a reboot?)")
                self._restart_streams(t, "the board is alive but its streams stopped")
            self._streams_since_hb = 0
        if mtype in self.streams_hz:
            self._last_stream_t = t
            self._streams_since_hb += 1
            if self._streams_since is None:
                self._streams_since = t
        self._stream_seen[mtype] = t
        # A reboot shows as a boot time going backwards (per message type: SERVO_OUTPUT_RAW's uint32
        # time_usec wraps every 71.6 min, time_boot_ms every 49.7 days; a wrap is not a reboot).
        boot_ms, wrap_ms = getattr(m, "time_boot_ms", None), 2 ** 32
        if boot_ms is None and mtype in BOOT_USEC_MESSAGES:
            boot_ms = m.time_usec // 1000
            wrap_ms = 2 ** 32 // 1000 if mtype == "SERVO_OUTPUT_RAW" else 2 ** 64 // 1000
        if boot_ms is not None:
            prev = self._boot_ms.get(mtype)
            if prev is not None and boot_ms + self._reorder_ms < prev and prev < wrap_ms - 5000:
                self.reboots += 1
                log.warning("mavlink: board %d/%d rebooted (%s boot time %d ms -> %d ms)",
                            src, comp, mtype, prev, boot_ms)
                self._boot_ms.clear()
                for fn in list(self._reboot_subs):
                    fn(t, f"the board rebooted ({mtype} boot time {prev} ms -> {boot_ms} ms)")
                self._restart_streams(t, "the board rebooted")
            self._boot_ms[mtype] = boot_ms
        if mtype == "COMMAND_ACK":
            self._acks[m.command] = (m.result, t)
        for fn in self._subs.get(mtype, ()):
            fn(m, t)

    def _svc_loop(self) -> None:
        while not self._stop.wait(0.004):
            now = self.clock()
            try:
                if now >= self._next_hb or now < self._next_hb - 2.0:
                    self._next_hb = now + 1.0
                    self.send_heartbeat()
                self._service_streams(now)
                for fn in list(self._service_hooks):
                    fn(now)
            except Exception:
                log.exception("mavlink: service tick failed")

    def stats(self) -> dict:
        tr = self.transport
        return {"transport": tr.kind, "connected": tr.up, "reconnects": self.reconnects,
                "connection_losses": self.transport_losses, "connect_attempts": tr.attempts,
                "last_transport_error": tr.last_error, "stream_restarts": self.stream_restarts,
                "tx_refused": tr.tx_refused}

    def close(self) -> None:
        self._stop.set()
        for th in (self._svc_thread, self._rx_thread):
            if th is not threading.current_thread():
                th.join(2.0)
        self.transport.close()


_LINKS: dict[tuple[str, int], MavLink] = {}
_LINKS_LOCK = threading.Lock()


def acquire_link(cfg: dict, clock) -> MavLink:
    key = (cfg["url"], cfg["sysid"])
    with _LINKS_LOCK:
        link = _LINKS.get(key)
        if link is None:
            link = MavLink(cfg["url"], cfg["baud"], sysid=cfg["sysid"], compid=cfg["compid"], clock=clock,
                           link_timeout_s=cfg["link_timeout_s"], heartbeat_timeout_s=cfg["heartbeat_timeout_s"],
                           target_system=cfg["target_system"])
            _LINKS[key] = link
        link.refs += 1
        return link


def release_link(link: MavLink) -> None:
    with _LINKS_LOCK:
        link.refs -= 1
        if link.refs <= 0:
            for k, v in list(_LINKS.items()):
                if v is link:
                    del _LINKS[k]
            link.close()


def link_options(s: Section) -> dict:
    url = s.string("url")
    if not url:
        s.fail("url", url, "a serial device path or a udp:/udpin:/udpout:/tcp: URL")
    return {
        "url": url,
        "baud": s.integer("baud", 115200, lo=1200, hi=12_000_000),
        "sysid": s.integer("gcs_sysid", 255, lo=1, hi=255),
        "compid": s.integer("compid", mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, lo=1, hi=255),
        "target_system": s.raw("target_system", None),
        "link_timeout_s": s.number("link_timeout_s", 0.5, lo=0.05, hi=1.0),
        "heartbeat_timeout_s": s.number("heartbeat_timeout_s", 3.0, lo=1.1, hi=30.0),
        "connect_timeout_s": s.number("connect_timeout_s", 10.0, lo=0.1),
    }
