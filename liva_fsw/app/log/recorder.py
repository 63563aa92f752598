"""The recorder: the control loop's one hand-off, and the thread that turns it into the operator's
view, written to an MCAP flight log and/or served live over the Foxglove WebSocket protocol
(foxglove-sdk, one ``foxglove.Context`` per sink).

The loop's side costs a tuple and a ``deque.append`` (:meth:`Recorder.tick`): no lock, no wake-up,
no encoding.  The publisher thread wakes every ``poll_s`` (10 ms), takes everything queued, and:

* packs ``/liva/control`` (every tick) and ``/liva/state`` (decimated) as fixed-layout CDR
  (:mod:`liva_fsw.app.log.schemas`), the transforms, paths, events and camera view as Foxglove's
  well-known messages (:mod:`liva_fsw.app.log.scene`);
* logs each message to the sinks that want it: the log at its rates, the live server at its own
  and only for channels a client subscribed to (an unwatched live server encodes nothing);
* once a second: loop timing from the ticks it received, and the flight metrics the loop handed
  over;
* every ``flush_interval_s``: closes the MCAP chunk, flushes and fsyncs, so that a SIGKILL loses at
  most that much; rotates to a new part at ``rotate_mb`` / ``rotate_s`` and keeps the log directory
  under ``keep_mb`` (oldest files first, never the current run's).

The queue is bounded (``queue_s`` seconds of ticks): when the publisher cannot keep up (a stalled
disk) ticks are dropped and counted (``/liva/timing.log_dropped``), never blocking the loop; with
``block_when_full`` (the fast simulated clock, where time waits for the computer) the loop waits
instead, so a simulated flight's log is complete.

A write error (a full disk) fails the log sink, not the flight: the policy is **keep flying and
say so**: the recorder reports it through ``on_health`` (the daemon raises an event, shows it in
``status`` and telemetry), keeps serving the live view, and every ``retry_s`` tries a new part file
when the disk has room again.
"""
from __future__ import annotations

import math
import os
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from liva_fsw.app.log import scene
from liva_fsw.app.log.schemas import ACTION_CODE, CONTROL, ENCAPSULATION, METRICS, MODE_CODE, STATE, TIMING

LOG_FORMAT = "liva-typed-1"
SEGMENT_S = 2.0            # the flown path goes out in segments of this length (each logged once)

TOPIC_CONTROL = "/liva/control"
TOPIC_STATE = "/liva/state"
TOPIC_TIMING = "/liva/timing"
TOPIC_METRICS = "/liva/metrics"
TOPIC_EVENTS = "/liva/events"
TOPIC_TF = "/tf"
TOPIC_POOL = "/liva/scene/pool"
TOPIC_REF_PATH = "/liva/scene/reference_path"
TOPIC_FLOWN_PATH = "/liva/scene/flown_path"
TOPIC_IMAGE = "/liva/camera/image"
TOPIC_ANNOTATIONS = "/liva/camera/annotations"
TOPIC_CALIBRATION = "/liva/camera/calibration"

CUSTOM = {TOPIC_CONTROL: CONTROL, TOPIC_STATE: STATE, TOPIC_TIMING: TIMING, TOPIC_METRICS: METRICS}


def _well_known():
    from foxglove.messages import CameraCalibration, CompressedImage, FrameTransforms, ImageAnnotations, Log, SceneUpdate
    return {TOPIC_EVENTS: Log, TOPIC_TF: FrameTransforms, TOPIC_POOL: SceneUpdate, TOPIC_REF_PATH: SceneUpdate,
            TOPIC_FLOWN_PATH: SceneUpdate, TOPIC_IMAGE: CompressedImage, TOPIC_ANNOTATIONS: ImageAnnotations,
            TOPIC_CALIBRATION: CameraCalibration}


# indexes of the tick tuple handed over by the loop (Recorder.tick)
(T_T, T_TM, T_MODE, T_ACTION, T_ETA_MEAS, T_OUT, T_REF, T_PWM, T_PWM_OUT, T_IMU_AGE, T_POS_AGE,
 T_COMPUTE, T_LATE, T_ETA_TRUE, T_SKIPPED, T_OVERRUNS) = range(16)

_NAN12 = np.full(12, np.nan, "<f4").tobytes()
_CTL_TAIL = struct.Struct("<II6H4B")       # compute_us, late_us, pwm_us[6], mode, action, saturated, ok
_U32 = 0xFFFFFFFF

LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}


@dataclass(frozen=True)
class SinkRates:
    """What one sink gets: every control tick (``control``), the state, transforms, flown path and
    camera image at their rates [Hz], and how often the static scene is sent again (0: only when a
    file starts)."""

    control: bool = True
    state_hz: float = 100.0
    tf_hz: float = 50.0
    path_hz: float = 10.0
    image_hz: float = 1.0
    image_scale: float = 0.5
    jpeg_quality: int = 70
    resend_static_s: float = 0.0


@dataclass
class LogHealth:
    ok: bool = True
    state: str = "off"           # off | writing | failed | closed
    file: str = ""
    files: list = field(default_factory=list)
    bytes: int = 0
    error: str = ""
    dropped: int = 0
    written: int = 0

    def as_dict(self) -> dict:
        return {"ok": self.ok, "state": self.state, "file": self.file, "parts": len(self.files),
                "bytes": self.bytes, "error": self.error, "dropped_ticks": self.dropped, "messages": self.written}


class _File:
    """The file object handed to the SDK's MCAP writer: remembers the OSError behind a failed
    write (the SDK reports only "I/O error") and counts bytes."""

    def __init__(self, path: Path):
        import fcntl
        self.path = path
        self.fh = open(path, "xb")
        # held while we write: another daemon's start-up recovery leaves a file in use alone
        fcntl.flock(self.fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self.fh.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def seek(self, offset: int, whence: int = 0) -> int:
        try:
            return self.fh.seek(offset, whence)     # a buffered seek writes the buffer out first
        except OSError as exc:
            self.error = exc
            raise

    def tell(self) -> int:
        return self.fh.tell()

    def flush(self) -> None:
        try:
            self.fh.flush()
        except OSError as exc:
            self.error = exc
            raise

    def fsync(self) -> None:
        os.fsync(self.fh.fileno())

    def close(self) -> None:
        try:
            self.fh.close()
        except OSError:
            pass


def _channels(ctx) -> dict:
    import foxglove
    ch = {}
    for topic, T in CUSTOM.items():
        ch[topic] = foxglove.Channel(topic, schema=foxglove.Schema(name=T.name, encoding="ros2msg",
                                                                   data=T.schema_text.encode()),
                                     message_encoding="cdr", context=ctx)
    for topic, M in _well_known().items():
        s = M.get_schema()
        ch[topic] = foxglove.Channel(topic, schema=foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data),
                                     message_encoding=s.encoding, context=ctx)
    return ch


class McapSink:
    """The flight log: MCAP parts written by the SDK through a file object of ours."""

    name = "log"

    def __init__(self, path: str | Path, rates: SinkRates, *, flush_interval_s: float = 0.5, fsync: bool = True,
                 rotate_mb: float = 256.0, rotate_s: float = 0.0, keep_mb: float = 0.0, retry_s: float = 5.0,
                 metadata: dict | None = None, compression_level: int = 0):
        import foxglove
        self.rates = rates
        self.base = Path(path)
        self.base.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = bool(fsync)
        self.rotate_bytes = int(rotate_mb * 1e6) if rotate_mb and rotate_mb > 0 else 0
        self.rotate_s = float(rotate_s or 0.0)
        self.keep_bytes = int(keep_mb * 1e6) if keep_mb and keep_mb > 0 else 0
        self.retry_s = float(retry_s)
        self.metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self.compression_level = int(compression_level)
        self.ctx = foxglove.Context()
        self.ch = _channels(self.ctx)
        self.health = LogHealth()
        self.part = 0
        self._f: _File | None = None
        self._w = None
        self._opened_wall = 0.0
        self._bytes_closed = 0
        self.on_new_file: Callable[[], None] | None = None
        self._next_retry = 0.0
        self._open_part()

    # -- files -------------------------------------------------------------------------------
    def _part_path(self, k: int) -> Path:
        if k == 1:
            return self.base
        return self.base.with_name(f"{self.base.stem}.{k}{self.base.suffix or '.mcap'}")

    def _open_part(self) -> None:
        import foxglove
        from foxglove.mcap import MCAPWriteOptions
        self.part += 1
        path = self._part_path(self.part)
        while path.exists():                 # never overwrite a log
            self.part += 1
            path = self._part_path(self.part)
        self._f = _File(path)
        opts = MCAPWriteOptions(chunk_size=4 << 20, compression_level=self.compression_level,
                                compression_threads=0)
        self._w = foxglove.open_mcap(self._f, context=self.ctx, writer_options=opts)
        self._opened_wall = time.monotonic()
        meta = dict(self.metadata)
        self._w.write_metadata("liva.config", meta) if meta else None
        self._w.write_metadata("liva.log", {"format": LOG_FORMAT, "part": str(self.part),
                                            "first_part": self.base.name,
                                            "previous_part": self._part_path(self.part - 1).name if self.part > 1 else "",
                                            "opened_wall_time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        self.health.state, self.health.ok, self.health.file = "writing", True, str(path)
        self.health.files.append(str(path))
        self._prune()
        if self.on_new_file is not None:
            self.on_new_file()

    def _close_part(self) -> None:
        w, f = self._w, self._f
        self._w, self._f = None, None
        if w is not None:
            try:
                w.close()
            finally:
                if f is not None:
                    self._bytes_closed += f.tell() if not f.fh.closed else 0
                    try:
                        if self.fsync:
                            f.fh.flush()
                            f.fsync()
                    except OSError:
                        pass
                    f.close()

    def _prune(self) -> None:
        """Keep the log directory under keep_mb: delete the oldest flight logs, never this run's."""
        if not self.keep_bytes:
            return
        mine = {Path(p).resolve() for p in self.health.files}
        logs = sorted((p for p in self.base.parent.glob("*.mcap") if p.resolve() not in mine),
                      key=lambda p: p.stat().st_mtime)
        total = sum(p.stat().st_size for p in self.base.parent.glob("*.mcap"))
        while logs and total > self.keep_bytes:
            p = logs.pop(0)
            try:
                size = p.stat().st_size
                p.unlink()
                total -= size
            except OSError:
                break

    # -- the publisher's calls ---------------------------------------------------------------
    def wants(self, topic: str) -> bool:
        return self._w is not None

    def log(self, topic: str, data: bytes, t_ns: int) -> None:
        if self._w is not None:
            self.ch[topic].log(data, log_time=t_ns)
            self.health.written += 1

    def _fail(self, exc: BaseException) -> str:
        err = self._f.error if self._f is not None and self._f.error is not None else exc
        msg = f"{type(err).__name__}: {err}"
        w, f = self._w, self._f
        self._w, self._f = None, None
        try:
            if w is not None:
                w.close()
        except Exception:        # noqa: BLE001 - the writer is already broken; what is on disk is recoverable
            pass
        if f is not None:
            f.close()
        self.health.ok, self.health.state, self.health.error = False, "failed", msg
        self._next_retry = time.monotonic() + self.retry_s
        return msg

    def flush(self) -> str | None:
        """Close the chunk, flush, fsync; a message when the log just failed (or resumed)."""
        if self._w is None:
            if self.health.state == "failed" and time.monotonic() >= self._next_retry:
                return self._retry()
            return None
        try:
            self._w.flush()
            if self.fsync:
                self._f.fsync()
            self.health.bytes = self._bytes_closed + self._f.tell()
        except Exception as exc:     # noqa: BLE001 - ENOSPC, EIO, EFBIG: the sink fails, the flight goes on
            return "flight log failed: " + self._fail(exc)
        if (self.rotate_bytes and self._f.tell() >= self.rotate_bytes) or \
                (self.rotate_s and time.monotonic() - self._opened_wall >= self.rotate_s):
            try:
                self._close_part()
                self._open_part()
            except Exception as exc:  # noqa: BLE001
                return "flight log failed at rotation: " + self._fail(exc)
        return None

    def _retry(self) -> str | None:
        self._next_retry = time.monotonic() + self.retry_s
        try:
            st = os.statvfs(self.base.parent)
            if st.f_bavail * st.f_frsize < 8e6:
                return None
            self._open_part()
        except Exception as exc:     # noqa: BLE001
            self.health.error = f"{type(exc).__name__}: {exc}"
            self._w, self._f = None, None
            self.health.state = "failed"
            return None
        return f"flight log resumed in {self.health.file}"

    def close(self) -> None:
        if self._w is not None:
            try:
                self._close_part()
                self.health.state = "closed"
            except Exception as exc:  # noqa: BLE001
                self._fail(exc)
        self.health.bytes = self._bytes_closed


class LiveSink:
    """The live view: a Foxglove WebSocket server on its own context.  ``host`` must already have
    passed the remote-access policy (liva_fsw.app.live.check_host)."""

    name = "live"

    def __init__(self, rates: SinkRates, *, host: str = "127.0.0.1", port: int = 8765, name: str = "liva-fsw"):
        import foxglove
        from foxglove.websocket import Capability
        self.rates = rates
        self.ctx = foxglove.Context()
        self.ch = _channels(self.ctx)
        self.resend = threading.Event()
        self.resend.set()
        self.subscriptions = 0
        sink = self

        class _Listener:
            def on_subscribe(self, client, channel):
                sink.subscriptions += 1
                sink.resend.set()

            def on_unsubscribe(self, client, channel):
                sink.subscriptions = max(0, sink.subscriptions - 1)

        self.server = foxglove.start_server(name=name, host=host, port=int(port), context=self.ctx,
                                            capabilities=[Capability.Time], server_listener=_Listener())
        self.host = host
        self.port = self.server.port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def wants(self, topic: str) -> bool:
        return self.ch[topic].has_sinks()

    def log(self, topic: str, data: bytes, t_ns: int) -> None:
        self.ch[topic].log(data, log_time=t_ns)

    def status(self, message: str, level: str) -> None:
        from foxglove import StatusLevel
        lv = {"warning": StatusLevel.Warning, "error": StatusLevel.Error, "fatal": StatusLevel.Error}.get(level, StatusLevel.Info)
        try:
            self.server.publish_status(message, lv)
        except Exception:           # noqa: BLE001 - a status line is best effort
            pass

    def time(self, t_ns: int) -> None:
        try:
            self.server.broadcast_time(t_ns)
        except Exception:           # noqa: BLE001
            pass

    def flush(self) -> None:
        return None

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception:           # noqa: BLE001
            pass


@dataclass
class SceneSetup:
    """What the scene is made of: the pool map (its box and markers), the camera (its mounting and
    intrinsics, when the position source is a camera), thruster coefficients."""

    pool_map: Any = None
    camera: Any = None


class Recorder:
    """The loop's hand-off and the publisher thread (see the module docstring)."""

    name = "recorder"

    def __init__(self, sinks: list, setup: SceneSetup, *, control_rate_hz: float, poll_s: float = 0.01,
                 queue_s: float = 30.0, block_when_full: bool = False, flush_interval_s: float = 0.5,
                 on_health: Callable[[str, str], None] | None = None):
        self.sinks = list(sinks)
        self.log_sink: McapSink | None = next((s for s in self.sinks if isinstance(s, McapSink)), None)
        self.live: LiveSink | None = next((s for s in self.sinks if isinstance(s, LiveSink)), None)
        self.setup = setup
        self.period = 1.0 / float(control_rate_hz)
        self.poll_s = float(poll_s)
        self.max_queue = max(1000, int(queue_s * control_rate_hz))
        self.block_when_full = bool(block_when_full)
        self.flush_interval_s = float(flush_interval_s)
        self.on_health = on_health
        self._ticks: deque = deque()
        self._other: deque = deque()
        self.gate = None                     # the daemon's DeadlineGate (app/daemon/gate.py), or None
        self._view = None                    # newest camera frame taken: (t, image, result)
        self._view_wall = -math.inf
        self._view_period = 1.0 / max((s.rates.image_hz for s in self.sinks), default=1.0)
        self.dropped = 0
        self._ticks_seen = 0
        self.errors = 0
        self.last_error = ""
        self._stop = False
        self._closed = False
        # publisher state
        self._next: dict = {}
        self._static_tf = scene.static_transforms(0.0, setup.camera)
        self._ref_msg: bytes | None = None
        self._mission_t0 = None
        self._flown: list[list] = [[]]       # segments of (x, y, z) (estimate)
        self._flown_true: list[list] = [[]]
        self._seg_t0 = None
        self._was_mission = False
        self._win = {"t0": None, "compute": [], "late": [], "n": 0}
        self._last_tick = None
        self._pool_msg = scene.pool_scene(0.0, setup.pool_map).encode() if setup.pool_map is not None else None
        self._calib_msg = scene.calibration(0.0, setup.camera).encode() if setup.camera is not None else None
        self._detector = None
        if self.log_sink is not None:
            self.log_sink.on_new_file = self._on_new_file
            self._on_new_file()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # ---- the loop's side (cheap, never blocks unless block_when_full) ------------------------
    def tick(self, item: tuple) -> None:
        """One control tick (the T_* tuple; arrays must not be mutated afterwards)."""
        q = self._ticks
        if len(q) >= self.max_queue:
            if not self.block_when_full:
                self.dropped += 1
                return
            gate = self.gate
            if gate is not None:            # the loop waits on this thread: it must not give way
                gate.in_pass = False
            while len(q) >= self.max_queue and not self._stop:
                time.sleep(0.001)
            if gate is not None:
                gate.in_pass = True
        q.append(item)

    def event(self, t: float, message: str, *, level: str = "info", name: str = "daemon") -> None:
        self._other.append(("event", t, message, level, name))

    def metrics(self, t: float, m) -> None:
        """The accumulated metrics of the current mission (a MissionMetrics; copied here)."""
        self._other.append(("metrics", t, m.mission, m.sums(), m.ticks, m.rate_hz, m.truth, m.final, m.complete))

    def mission(self, t: float, ref_obj, duration_s: float) -> None:
        self._other.append(("mission", t, ref_obj, duration_s))

    def camera_view(self, frame, result) -> None:
        """The camera worker's tap (its thread): keeps the newest frame at the image rate."""
        wall = time.monotonic()
        if wall - self._view_wall < self._view_period or frame is None or frame.image is None:
            return
        self._view_wall = wall
        self._view = (float(frame.t), np.array(frame.image, copy=True), result)

    @property
    def health(self) -> dict:
        h = self.log_sink.health.as_dict() if self.log_sink is not None else {"ok": True, "state": "off"}
        h["dropped_ticks"] = self.dropped
        if self.live is not None:
            h["live"] = self.live.url
        return h

    @property
    def log_ok(self) -> bool:
        return self.log_sink is None or self.log_sink.health.ok

    # ---- publisher thread --------------------------------------------------------------------
    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval_s
        while True:
            stop = self._stop
            try:
                self._drain()
            except Exception as exc:    # noqa: BLE001 - a bad record must not kill the recorder
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            if stop and self._was_mission and self._last_tick is not None:
                self._guard(self._send_flown, self._last_tick[T_T], len(self._flown) - 1)
            if time.monotonic() >= next_flush or stop:
                next_flush = time.monotonic() + self.flush_interval_s
                if self.gate is not None:
                    self.gate.wait()
                self._flush()
            if stop:
                return
            time.sleep(self.poll_s)

    def _flush(self) -> None:
        for s in self.sinks:
            msg = s.flush()
            if msg and self.on_health is not None:
                failed = not self.log_ok
                self.on_health(msg, "error" if failed else "info")
                if self.live is not None:
                    self.live.status(msg, "error" if failed else "info")

    def _drain(self) -> None:
        q, o = self._ticks, self._other
        gate = self.gate
        while o:
            if gate is not None:
                gate.wait()
            self._guard(self._handle_other, o.popleft())
        n = len(q)
        for _ in range(n):
            if gate is not None:            # off the GIL across the control loop's deadlines
                gate.wait()
            self._guard(self._tick, q.popleft())
        v = self._view
        if v is not None:
            self._view = None
            self._guard(self._camera, *v)

    def _guard(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as exc:    # noqa: BLE001 - one bad record must not cost the others
            self.errors += 1
            self.last_error = f"{fn.__name__}: {type(exc).__name__}: {exc}"

    def _send(self, topic: str, t: float, data: bytes, sinks=None) -> None:
        ns = int(max(0.0, t) * 1e9)
        for s in sinks if sinks is not None else self.sinks:
            if s.wants(topic):
                s.log(topic, data, ns)

    def _due(self, key: str, sink, t: float, hz: float) -> bool:
        if hz <= 0:
            return False
        k = (key, sink.name)
        nxt = self._next.get(k)
        if nxt is None or t >= nxt - 1e-9:
            self._next[k] = t + 1.0 / hz if nxt is None or t - nxt > 1.0 / hz else nxt + 1.0 / hz
            return True
        return False

    def _on_new_file(self) -> None:
        """A log part starts: the static scene and the mission so far go in first."""
        s = [self.log_sink]
        t = self._last_tick[T_T] if self._last_tick is not None else 0.0
        if self._pool_msg is not None:
            self._send(TOPIC_POOL, t, self._pool_msg, s)
        if self._calib_msg is not None:
            self._send(TOPIC_CALIBRATION, t, self._calib_msg, s)
        if self._ref_msg is not None:
            self._send(TOPIC_REF_PATH, t, self._ref_msg, s)
        for k in range(len(self._flown)):
            self._send_flown(t, k, s)

    def _handle_other(self, item) -> None:
        kind = item[0]
        if kind == "event":
            from foxglove.messages import Log, LogLevel
            _, t, message, level, name = item
            lv = (LogLevel.Unknown, LogLevel.Debug, LogLevel.Info, LogLevel.Warning, LogLevel.Error,
                  LogLevel.Fatal)[LEVELS.get(level, 2)]
            self._send(TOPIC_EVENTS, t, Log(timestamp=scene.stamp(t), level=lv, message=message, name=name).encode())
            if self.live is not None and level in ("warning", "error", "fatal"):
                self.live.status(message, level)
        elif kind == "metrics":
            _, t, mission, sums, ticks, rate, truth, final, complete = item
            rec = METRICS.empty()
            rec["t_mission"], rec["mission_s"] = sums[14], sums[15]
            rec["iae"], rec["itae"], rec["isci"], rec["ivci"] = sums[0:6], sums[6:12], sums[12], sums[13]
            rec["rate_hz"], rec["mission"], rec["ticks"] = rate, mission, ticks
            rec["final"], rec["truth"], rec["complete"] = int(final), int(truth), int(complete)
            self._send(TOPIC_METRICS, t, METRICS.encode(rec[0]))
        elif kind == "mission":
            from foxglove.messages import SceneEntityDeletion, SceneEntityDeletionType, SceneUpdate
            _, t, ref_obj, duration = item
            self._ref_msg = scene.reference_path(t, ref_obj, duration).encode()
            self._send(TOPIC_REF_PATH, t, self._ref_msg)
            clear = SceneUpdate(deletions=[SceneEntityDeletion(timestamp=scene.stamp(t),
                                                               type=SceneEntityDeletionType.All)]).encode()
            self._send(TOPIC_FLOWN_PATH, t, clear)
            self._flown, self._flown_true, self._seg_t0 = [[]], [[]], t

    def _send_flown(self, t: float, k: int, sinks=None) -> None:
        ents = []
        if len(self._flown[k]) >= 2:
            ents.append(scene.path_entity(t, f"flown-{k}", np.array(self._flown[k]), scene.FLOWN))
        if k < len(self._flown_true) and len(self._flown_true[k]) >= 2:
            ents.append(scene.path_entity(t, f"true-{k}", np.array(self._flown_true[k]), scene.TRUE, 2.0))
        if ents:
            from foxglove.messages import SceneUpdate
            self._send(TOPIC_FLOWN_PATH, t, SceneUpdate(entities=ents).encode(), sinks)

    def _tick(self, it: tuple) -> None:
        t = it[T_T]
        self._last_tick = it
        self._ticks_seen += 1
        out = it[T_OUT]
        mode = MODE_CODE.get(it[T_MODE], 0)
        action = ACTION_CODE.get(it[T_ACTION], 0)
        # /liva/control: every tick
        want_ctl = [s for s in self.sinks if s.rates.control and s.wants(TOPIC_CONTROL)]
        if want_ctl:
            if out is not None:
                head = np.concatenate((out.F_hat, out.thrust_n)).astype("<f4").tobytes()
                sat = 0
                for i, v in enumerate(out.saturated.tolist()):
                    if v:
                        sat |= 1 << i
                ok = 1 if out.ok else 0
            else:
                head, sat, ok = _NAN12, 0, 0
            pwm = it[T_PWM].tolist()
            data = (ENCAPSULATION + head
                    + _CTL_TAIL.pack(min(int(it[T_COMPUTE] * 1e6 + 0.5), _U32), min(int(it[T_LATE] * 1e6 + 0.5), _U32),
                                     *(min(max(int(v + 0.5), 0), 65535) for v in pwm[:6]), mode, action, sat & 0xFF, ok))
            ns = int(max(0.0, t) * 1e9)
            for s in want_ctl:
                s.log(TOPIC_CONTROL, data, ns)
        # timing window (1 s of daemon time)
        w = self._win
        if w["t0"] is None:
            w["t0"] = t
        w["compute"].append(it[T_COMPUTE])
        w["late"].append(it[T_LATE])
        w["n"] += 1
        if t - w["t0"] >= 1.0:
            self._timing(t, it)
        # /liva/state, /tf, flown path: decimated per sink
        state_sinks = [s for s in self.sinks if self._due("state", s, t, s.rates.state_hz) and s.wants(TOPIC_STATE)]
        if state_sinks:
            self._send(TOPIC_STATE, t, self._state(it, out, mode, action), state_sinks)
        tf_sinks = [s for s in self.sinks if self._due("tf", s, t, s.rates.tf_hz) and s.wants(TOPIC_TF)]
        eta_hat = out.eta_hat if out is not None and out.ok else None
        if tf_sinks:
            self._send(TOPIC_TF, t, scene.transforms(t, eta_hat if eta_hat is not None else it[T_ETA_MEAS],
                                                     it[T_ETA_TRUE], self._static_tf).encode(), tf_sinks)
        in_mission = mode == MODE_CODE["mission"]
        if self._was_mission and not in_mission and self._seg_t0 is not None:
            self._send_flown(t, len(self._flown) - 1)       # the mission ended: its last segment
        self._was_mission = in_mission
        if self._seg_t0 is not None and in_mission and self._due("path", self, t, 10.0):
            if eta_hat is not None:
                self._flown[-1].append(tuple(float(v) for v in eta_hat[:3]))
            et = it[T_ETA_TRUE]
            if et is not None:
                self._flown_true[-1].append(tuple(float(v) for v in et[:3]))
            if self.live is not None and self._due("path_pub", self.live, t, 2.0):
                self._send_flown(t, len(self._flown) - 1, [self.live])
            if t - self._seg_t0 >= SEGMENT_S:        # the segment is done: every sink gets it once
                self._send_flown(t, len(self._flown) - 1)
                self._flown.append(self._flown[-1][-1:])
                self._flown_true.append(self._flown_true[-1][-1:])
                self._seg_t0 = t
        live = self.live
        if live is not None:
            if self._due("time", live, t, 10.0):
                live.time(int(max(0.0, t) * 1e9))
            if live.resend.is_set() or (live.rates.resend_static_s and self._due("static", live, t,
                                                                                  1.0 / live.rates.resend_static_s)):
                live.resend.clear()
                for topic, msg in ((TOPIC_POOL, self._pool_msg), (TOPIC_CALIBRATION, self._calib_msg),
                                   (TOPIC_REF_PATH, self._ref_msg)):
                    if msg is not None:
                        self._send(topic, t, msg, [live])
                for k in range(len(self._flown)):
                    self._send_flown(t, k, [live])

    def _state(self, it, out, mode, action) -> bytes:
        rec = STATE.empty()
        r = rec[0]
        r["t_mission"] = it[T_TM]
        r["eta_meas"] = it[T_ETA_MEAS]
        ref = it[T_REF]
        r["r"], r["r_dot"] = ref[0], ref[1]
        if out is not None:
            r["eta_hat"], r["eta_dot_hat"], r["e"] = out.eta_hat, out.eta_dot_hat, out.e
            r["u"], r["tau_c"] = out.u, out.tau_c
            r["ok"] = int(bool(out.ok))
        et = it[T_ETA_TRUE]
        if et is not None:
            r["eta_true"] = et
            e = np.asarray(et, float) - ref[0]
            e[3:] = (e[3:] + math.pi) % (2 * math.pi) - math.pi
            r["e_real"] = e
        po = it[T_PWM_OUT]
        if po is not None:
            p = np.full(6, np.nan)
            p[:min(6, len(po))] = np.asarray(po, float)[:6]
            r["pwm_out_us"] = p
        r["imu_age_s"], r["pos_age_s"] = min(it[T_IMU_AGE], 3.4e38), min(it[T_POS_AGE], 3.4e38)
        r["mode"], r["action"], r["log_ok"] = mode, action, int(self.log_ok)
        return STATE.encode(r)

    def _timing(self, t: float, it) -> None:
        w = self._win
        c = np.asarray(w["compute"]) * 1e6
        lt = np.asarray(w["late"]) * 1e6
        rec = TIMING.empty()
        r = rec[0]
        span = t - w["t0"]
        r["window_s"] = span
        r["rate_hz"] = (w["n"] - 1) / span if span > 0 else np.nan
        r["compute_median_us"], r["compute_p99_us"], r["compute_max_us"] = np.median(c), np.percentile(c, 99), c.max()
        r["late_median_us"], r["late_p99_us"], r["late_max_us"] = np.median(lt), np.percentile(lt, 99), lt.max()
        r["skipped"], r["overruns"] = it[T_SKIPPED], it[T_OVERRUNS]
        r["ticks"] = self._ticks_seen
        r["log_dropped"] = self.dropped
        self._send(TOPIC_TIMING, t, TIMING.encode(r))
        self._win = {"t0": t, "compute": [it[T_COMPUTE]], "late": [it[T_LATE]], "n": 1}

    # ---- the camera view ---------------------------------------------------------------------
    def _camera(self, t: float, image: np.ndarray, res) -> None:
        import cv2
        for s in self.sinks:
            if not (self._due("image", s, t, s.rates.image_hz) and (s.wants(TOPIC_IMAGE) or s.wants(TOPIC_ANNOTATIONS))):
                continue
            grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            detected = self._detect(grey)
            projected = self._project(res)
            scale = float(s.rates.image_scale)
            img = image if scale == 1.0 else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(s.rates.jpeg_quality)])
            if not ok:
                continue
            from foxglove.messages import CompressedImage
            self._send(TOPIC_IMAGE, t, CompressedImage(timestamp=scene.stamp(t), frame_id=scene.FRAME_CAMERA,
                                                       data=jpg.tobytes(), format="jpeg").encode(), [s])
            self._send(TOPIC_ANNOTATIONS, t, scene.annotations(t, scale, detected, res, projected).encode(), [s])

    def _detect(self, grey):
        pm = self.setup.pool_map
        if pm is None or not hasattr(pm, "aruco_dictionary"):
            return None
        import cv2
        if self._detector is None:
            self._detector = cv2.aruco.ArucoDetector(pm.aruco_dictionary(), cv2.aruco.DetectorParameters())
        corners, ids, _ = self._detector.detectMarkers(grey)
        return corners, ids

    def _project(self, res):
        """Map markers wholly in the frame at the fix's pose (where they should be seen)."""
        cam, pm = self.setup.camera, self.setup.pool_map
        if res is None or res.fix is None or cam is None or not getattr(pm, "markers", None):
            return None
        import cv2

        from liva_fsw.core.rotations import R_from_euler
        R_pb = R_from_euler(np.asarray(res.fix.euler, float))
        R_pc = R_pb @ cam.mount_R
        p_c = np.asarray(res.fix.xyz, float) + R_pb @ cam.mount_position
        R_cp = R_pc.T
        rvec, _ = cv2.Rodrigues(R_cp)
        tvec = -R_cp @ p_c
        out = {}
        for mid, m in pm.markers.items():
            c = m.corners()
            if np.any((c - p_c) @ R_pc[:, 2] <= 0.05):       # behind the camera
                continue
            px, _ = cv2.projectPoints(c, rvec, tvec, cam.K.astype(float), cam.dist.astype(float))
            px = px.reshape(4, 2)
            if np.any((px[:, 0] < 0) | (px[:, 0] > cam.width - 1) | (px[:, 1] < 0) | (px[:, 1] > cam.height - 1)):
                continue                                   # only markers wholly in the frame
            out[mid] = px
        return out

    # ---- end -----------------------------------------------------------------------------------
    def close(self, timeout: float = 10.0) -> None:
        """Everything queued written, the files finished, the server stopped; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop = True
        self._thread.join(timeout)
        for s in self.sinks:
            try:
                s.close()
            except Exception as exc:     # noqa: BLE001 - closing never raises to the daemon
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
