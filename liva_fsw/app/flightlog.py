"""The FIRST flight-log format: MCAP files with JSON-schema channels.  The daemon now writes the
typed, compact log of :mod:`liva_fsw.app.log` (foxglove-sdk); this module stays to read (and, for
test fixtures, write) logs of the first format, and :func:`read_log` reads both (a typed log is
presented in this module's :class:`LogContents` shape: its events, and one dict per control tick).

Channels (topic -> schema):

* ``/liva/tick`` -> ``liva.ControlTick``: every control tick: time, measured dt, mode, measured
  eta, estimate (eta_hat, eta_dot_hat), reference (r, r_dot, r_ddot), error e = eta_hat - r, F_hat,
  u, tau_c, thrust, commanded PWM, the PWM the board reports, saturation flags, compute time, lateness.
* ``/liva/pose`` and ``/liva/reference_pose`` -> ``foxglove.PoseInFrame`` (frame ``pool_ned``), at
  a decimated rate, so Foxglove's 3D panel shows vehicle and reference without plugins.
* ``/liva/events`` -> ``foxglove.Log``: state transitions, failsafe events, commands, errors.
* metadata record ``liva.config``: the daemon config, controller, vehicle id, versions.

Writes never happen on the control loop's thread: :class:`FlightLog` puts plain tuples on a queue
and a writer thread serialises them, and every ``flush_interval_s`` (at most 1 s) it closes the
current chunk, flushes and (optionally) fsyncs, so a SIGKILL loses at most the last interval and
everything before it stays readable.  ``close()`` writes the summary and index (``finish()``).

A file cut short (SIGKILL, power loss) has no summary; :func:`read_log` reads it record by record
up to the last complete chunk and says that it was truncated, and :func:`recover` rewrites it as a
complete, indexed MCAP file.
"""
from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from liva_fsw.core.rotations import quat_from_euler

FRAME_ID = "pool_ned"

_VEC6 = {"type": "array", "items": {"type": "number"}, "minItems": 6, "maxItems": 6}
_TIME = {
    "type": "object", "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}

TICK_SCHEMA = {
    "title": "liva.ControlTick",
    "description": "One control tick of the LIVA flight daemon (SI units, NED pool frame)",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "t": {"type": "number", "description": "daemon monotonic time [s]"},
        "t_mission": {"type": "number", "description": "time since mission start [s] (-1 when none)"},
        "dt": {"type": "number", "description": "measured tick period given to the controller [s]"},
        "mode": {"type": "string"},
        "action": {"type": "string", "description": "failsafe action in force ('' when none)"},
        "eta_meas": _VEC6, "eta_hat": _VEC6, "eta_dot_hat": _VEC6,
        "r": _VEC6, "r_dot": _VEC6, "r_ddot": _VEC6,
        "e": _VEC6, "F_hat": _VEC6, "u": _VEC6, "tau_c": _VEC6,
        "thrust_n": _VEC6, "pwm_us": _VEC6,
        "pwm_out_us": {"type": "array", "items": {"type": "number"}},
        "saturated": {"type": "array", "items": {"type": "boolean"}},
        "ok": {"type": "boolean"},
        "imu_age_s": {"type": "number"}, "pos_age_s": {"type": "number"},
        "compute_s": {"type": "number"}, "late_s": {"type": "number"},
        "eta_true": dict(_VEC6, description="simulated backend only: the true state"),
    },
}

# foxglove.PoseInFrame / foxglove.Log as published in foxglove/schemas (jsonschema flavour).
POSE_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {
            "type": "object", "title": "foxglove.Pose",
            "properties": {
                "position": {"type": "object", "title": "foxglove.Vector3",
                             "properties": {k: {"type": "number"} for k in "xyz"}},
                "orientation": {"type": "object", "title": "foxglove.Quaternion",
                                "properties": {k: {"type": "number"} for k in "xyzw"}},
            },
        },
    },
}

LOG_SCHEMA = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {"type": "integer", "description": "1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
}

LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}

TOPIC_TICK = "/liva/tick"
TOPIC_POSE = "/liva/pose"
TOPIC_REF_POSE = "/liva/reference_pose"
TOPIC_EVENTS = "/liva/events"


def _stamp(t: float) -> dict:
    t = max(0.0, t)
    sec = int(t)
    return {"sec": sec, "nsec": int(round((t - sec) * 1e9)) % 1_000_000_000}


def _orientation(euler) -> dict:
    """ZYX Euler angles -> a Foxglove orientation {x, y, z, w} (liva_fsw.core.rotations)."""
    w, x, y, z = (float(v) for v in quat_from_euler(euler))
    return {"w": w, "x": x, "y": y, "z": z}


def _clean(v) -> Any:
    """JSON-safe: numpy -> lists, non-finite floats -> None (JSON has no NaN)."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list):
        return [_clean(x) for x in v]
    return v


@dataclass
class TickRecord:
    """What the loop hands to the log each tick (arrays are the loop's own fresh copies)."""

    t: float
    t_mission: float
    dt: float
    mode: str
    action: str
    eta_meas: np.ndarray
    out: Any                    # the pipeline's TickOutput (numpy fields), or None
    ref: np.ndarray             # (3, 6)
    pwm_us: np.ndarray
    pwm_out_us: np.ndarray | None
    imu_age_s: float
    pos_age_s: float
    compute_s: float
    late_s: float
    eta_true: np.ndarray | None = None   # simulated backend only: the truth, for the paper's e_real


class FlightLog:
    """An MCAP flight log written by a background thread."""

    def __init__(self, path: str | Path, *, flush_interval_s: float = 0.5, fsync: bool = True,
                 pose_decimation: int = 20, metadata: dict | None = None):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync = fsync
        self.pose_decimation = max(1, int(pose_decimation))
        self._fh = open(self.path, "wb")
        try:
            comp = CompressionType.ZSTD
            import zstandard  # noqa: F401
        except ImportError:
            comp = CompressionType.NONE
        # chunk_size large: chunks are closed by time (flush), which bounds what a crash loses.
        self._w = Writer(self._fh, chunk_size=64 * 1024 * 1024, compression=comp)
        self._w.start(profile="", library="liva-fsw")
        enc = "jsonschema"
        sid_tick = self._w.register_schema(TICK_SCHEMA["title"], enc, json.dumps(TICK_SCHEMA).encode())
        sid_pose = self._w.register_schema(POSE_SCHEMA["title"], enc, json.dumps(POSE_SCHEMA).encode())
        sid_log = self._w.register_schema(LOG_SCHEMA["title"], enc, json.dumps(LOG_SCHEMA).encode())
        self._ch = {
            TOPIC_TICK: self._w.register_channel(TOPIC_TICK, "json", sid_tick),
            TOPIC_POSE: self._w.register_channel(TOPIC_POSE, "json", sid_pose),
            TOPIC_REF_POSE: self._w.register_channel(TOPIC_REF_POSE, "json", sid_pose),
            TOPIC_EVENTS: self._w.register_channel(TOPIC_EVENTS, "json", sid_log),
        }
        if metadata:
            self._w.add_metadata("liva.config", {k: str(v) for k, v in metadata.items()})
        self._w.flush()
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._seq = 0
        self._ticks = 0
        self.written = 0
        self.errors = 0
        self.last_error = ""
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="flightlog", daemon=True)
        self._thread.start()

    # ---- loop side: cheap, never blocks ---------------------------------------------------

    def tick(self, rec: TickRecord) -> None:
        if not self._closed:
            self._q.put(("tick", rec))

    def event(self, t: float, message: str, *, level: str = "info", name: str = "daemon") -> None:
        if not self._closed:
            self._q.put(("event", (t, LEVELS.get(level, 2), message, name)))

    # ---- writer thread ---------------------------------------------------------------------

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval_s
        while True:
            timeout = max(0.0, next_flush - time.monotonic())
            try:
                item = self._q.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is not None:
                if item[0] == "stop":
                    break
                try:
                    self._write(item)
                except Exception as exc:  # a bad record must not kill the log
                    self.errors += 1
                    self.last_error = repr(exc)
            if time.monotonic() >= next_flush:
                self._flush()
                next_flush = time.monotonic() + self.flush_interval_s
        # drain what is left, then finish
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
            if item[0] != "stop":
                try:
                    self._write(item)
                except Exception as exc:
                    self.errors += 1
                    self.last_error = repr(exc)

    def _flush(self) -> None:
        try:
            self._w.flush()
            if self.fsync:
                os.fsync(self._fh.fileno())
        except Exception as exc:
            self.errors += 1
            self.last_error = repr(exc)

    def _add(self, topic: str, t: float, msg: dict) -> None:
        ns = int(max(0.0, t) * 1e9)
        self._seq += 1
        self._w.add_message(self._ch[topic], log_time=ns, data=json.dumps(msg, separators=(",", ":")).encode(),
                            publish_time=ns, sequence=self._seq)
        self.written += 1

    def _write(self, item) -> None:
        kind, payload = item
        if kind == "event":
            t, level, message, name = payload
            self._add(TOPIC_EVENTS, t, {"timestamp": _stamp(t), "level": level, "message": message,
                                        "name": name, "file": "", "line": 0})
            return
        rec: TickRecord = payload
        o = rec.out
        z6 = [0.0] * 6
        msg = {
            "timestamp": _stamp(rec.t), "t": rec.t, "t_mission": rec.t_mission, "dt": rec.dt,
            "mode": rec.mode, "action": rec.action,
            "eta_meas": _clean(rec.eta_meas),
            "eta_hat": _clean(o.eta_hat) if o is not None else z6,
            "eta_dot_hat": _clean(o.eta_dot_hat) if o is not None else z6,
            "r": _clean(rec.ref[0]), "r_dot": _clean(rec.ref[1]), "r_ddot": _clean(rec.ref[2]),
            "e": _clean(o.e) if o is not None else z6,
            "F_hat": _clean(o.F_hat) if o is not None else z6,
            "u": _clean(o.u) if o is not None else z6,
            "tau_c": _clean(o.tau_c) if o is not None else z6,
            "thrust_n": _clean(o.thrust_n) if o is not None else z6,
            "pwm_us": _clean(rec.pwm_us),
            "pwm_out_us": _clean(rec.pwm_out_us) if rec.pwm_out_us is not None else [],
            "saturated": [bool(s) for s in o.saturated] if o is not None else [False] * 6,
            "ok": bool(o.ok) if o is not None else True,
            "imu_age_s": _clean(float(rec.imu_age_s)), "pos_age_s": _clean(float(rec.pos_age_s)),
            "compute_s": rec.compute_s, "late_s": rec.late_s,
        }
        if rec.eta_true is not None:
            msg["eta_true"] = _clean(rec.eta_true)
        self._add(TOPIC_TICK, rec.t, msg)
        self._ticks += 1
        if self._ticks % self.pose_decimation == 1 or self.pose_decimation == 1:
            eta = o.eta_hat if o is not None else rec.eta_meas
            for topic, v in ((TOPIC_POSE, eta), (TOPIC_REF_POSE, rec.ref[0])):
                if np.all(np.isfinite(v)):
                    self._add(topic, rec.t, {
                        "timestamp": _stamp(rec.t), "frame_id": FRAME_ID,
                        "pose": {"position": {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])},
                                 "orientation": _orientation(v[3:6])}})

    def close(self, timeout: float = 30.0) -> None:
        """Write everything queued, the summary and the index; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._q.put(("stop", None))
        self._thread.join(timeout)
        try:
            self._w.finish()
            self._fh.flush()
            if self.fsync:
                os.fsync(self._fh.fileno())
        finally:
            self._fh.close()


# ---- reading ----------------------------------------------------------------------------------

@dataclass
class LogContents:
    path: str
    truncated: bool
    ticks: list[dict] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)
    schemas: dict = field(default_factory=dict)      # topic -> schema name
    error: str = ""

    def arrays(self, *, mission_only: bool = True) -> dict[str, np.ndarray]:
        """Per-tick arrays (N,) / (N, 6) of the ticks (by default only those of the mission)."""
        ticks = [k for k in self.ticks if (k["t_mission"] >= 0 or not mission_only)]
        out: dict[str, np.ndarray] = {}
        if not ticks:
            return out
        for key in ("t", "t_mission", "dt", "compute_s", "late_s"):
            out[key] = np.array([k[key] for k in ticks], dtype=float)
        for key in ("eta_meas", "eta_hat", "eta_dot_hat", "r", "r_dot", "r_ddot", "e", "F_hat", "u",
                    "tau_c", "thrust_n", "pwm_us"):
            out[key] = np.array([[np.nan if x is None else x for x in k[key]] for k in ticks], dtype=float)
        if all("eta_true" in k for k in ticks):
            out["eta_true"] = np.array([[np.nan if x is None else x for x in k["eta_true"]] for k in ticks], dtype=float)
        out["mode"] = np.array([k["mode"] for k in ticks])
        return out


def _typed_contents(path: str) -> LogContents | None:
    """A typed log (liva_fsw.app.log) as LogContents, or None when the file is of the first format."""
    from liva_fsw.app.log.reader import read_flight, mode_names, action_names
    fl = read_flight(path)
    if fl.legacy is not None or not fl.format.startswith("liva-typed"):
        return None
    res = LogContents(path=path, truncated=fl.truncated, metadata=dict(fl.metadata), error=fl.error,
                      schemas={k: v["schema"] for k, v in fl.channels.items()})
    res.events = [{"timestamp": _stamp(e["t"]), "level": e["level"], "message": e["message"], "name": e["name"]}
                  for e in fl.events]
    c = fl.control
    modes, actions = mode_names(c["mode"]), action_names(c["action"])
    for k in range(len(c)):
        res.ticks.append({"t": float(fl.control_t[k]), "mode": str(modes[k]), "action": str(actions[k]),
                          "F_hat": c["f_hat"][k].tolist(), "thrust_n": c["thrust_n"][k].tolist(),
                          "pwm_us": c["pwm_us"][k].tolist(), "ok": bool(c["ok"][k]),
                          "compute_s": float(c["compute_us"][k]) * 1e-6, "late_s": float(c["late_us"][k]) * 1e-6})
    return res


def read_log(path: str | Path) -> LogContents:
    """Read a flight log of either format, complete or cut short.  Never raises on a truncated tail."""
    typed = _typed_contents(str(path))
    if typed is not None:
        return typed
    return _read_json_log(path)


def _read_json_log(path: str | Path) -> LogContents:
    """Read a log of the first format (JSON messages on /liva/tick)."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    path = str(path)
    res = LogContents(path=path, truncated=True)
    schemas: dict[int, str] = {}
    channels: dict[int, str] = {}
    with open(path, "rb") as fh:
        reader = StreamReader(fh, record_size_limit=1 << 30)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                    res.schemas[rec.topic] = schemas.get(rec.schema_id, "")
                elif isinstance(rec, Metadata):
                    res.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic == TOPIC_TICK:
                        res.ticks.append(json.loads(rec.data))
                    elif topic == TOPIC_EVENTS:
                        res.events.append(json.loads(rec.data))
            res.truncated = False
        except (McapError, EOFError, ValueError, OSError, Exception) as exc:  # a cut-short tail
            res.error = f"{type(exc).__name__}: {exc}"
    return res


def recover(src: str | Path, dst: str | Path) -> LogContents:
    """Rewrite a (possibly truncated) log as a complete, indexed MCAP file; returns what was kept."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    contents = LogContents(path=str(src), truncated=True)
    with open(src, "rb") as fh, open(dst, "wb") as out:
        w = Writer(out)
        w.start(library="liva-fsw recover")
        smap: dict[int, int] = {}
        cmap: dict[int, int] = {}
        try:
            for rec in StreamReader(fh, record_size_limit=1 << 30).records:
                if isinstance(rec, Schema) and rec.id not in smap:
                    smap[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel) and rec.id not in cmap:
                    cmap[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                      smap.get(rec.schema_id, 0), dict(rec.metadata))
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Message) and rec.channel_id in cmap:
                    w.add_message(cmap[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
            contents.truncated = False
        except (McapError, Exception) as exc:
            contents.error = f"{type(exc).__name__}: {exc}"
        w.finish()
    return contents
