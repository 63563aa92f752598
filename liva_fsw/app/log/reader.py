"""Reading flight logs of both formats, complete or cut short, and recovering cut ones.

* the typed log (``liva.log`` metadata ``format = liva-typed-1``, written by
  :mod:`liva_fsw.app.log.recorder`): ``/liva/control``, ``/liva/state``, ``/liva/timing``,
  ``/liva/metrics`` (CDR, decoded here with numpy from the schema's fixed layout), events and scene
  channels (protobuf, Foxglove's schemas, decoded with mcap-protobuf-support);
* the first format (``/liva/tick``, JSON, :mod:`liva_fsw.app.flightlog`), read by that module.

Records are read in file order with the MCAP stream reader, so a file cut short by SIGKILL or a
power loss is read up to its last complete chunk (``truncated`` says so, ``error`` says where it
stopped).  :func:`recover` rewrites such a file as a complete, indexed MCAP file (the stock
readers need its summary); :func:`recover_dir` does it for every cut log of a directory (the
daemon calls it at start-up).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liva_fsw.app.log.schemas import ACTIONS, CONTROL, METRICS, MODES, STATE, TIMING, parse_schema

MAGIC = b"\x89MCAP0\r\n"
_CUSTOM_BY_NAME = {T.name: T for T in (CONTROL, STATE, TIMING, METRICS)}


@dataclass
class Flight:
    """What a log holds.  Typed logs fill ``control``/``state``/``timing``/``metrics`` (structured
    arrays, with their log times in seconds in ``*_t``); ``legacy`` is the old format's
    :class:`~liva_fsw.app.flightlog.LogContents`."""

    path: str
    format: str = ""
    truncated: bool = True
    error: str = ""
    metadata: dict = field(default_factory=dict)
    channels: dict = field(default_factory=dict)      # topic -> {schema, schema_encoding, encoding, messages, bytes}
    events: list = field(default_factory=list)        # {t, level, message, name}
    control_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    control: np.ndarray = field(default_factory=lambda: np.zeros(0, CONTROL.dtype))
    state_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    state: np.ndarray = field(default_factory=lambda: np.zeros(0, STATE.dtype))
    timing_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    timing: np.ndarray = field(default_factory=lambda: np.zeros(0, TIMING.dtype))
    metrics_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    metrics: np.ndarray = field(default_factory=lambda: np.zeros(0, METRICS.dtype))
    raw: dict = field(default_factory=dict)           # topic -> [(t, bytes)] (scene channels, when asked)
    schemas: dict = field(default_factory=dict)       # topic -> mcap Schema record
    legacy: object = None
    t_first: float = 0.0                              # log time of the earliest / latest message [s]
    t_last: float = 0.0

    @property
    def config(self) -> dict:
        return self.metadata.get("liva.config", {})

    def describe_cut(self) -> str:
        return (f"{self.path} was cut short ({self.error or 'no summary'}); it was read up to its last "
                f"complete chunk. To make it readable by other MCAP tools: liva-fsw log recover {self.path} "
                f"{Path(self.path).with_suffix('').name}.recovered.mcap (the daemon also recovers the logs "
                f"of its log directory when it starts).")


def is_complete(path: str | Path) -> bool:
    """True when the file ends with an MCAP footer and the closing magic (it has its summary)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            if size < 8 + 29 + 8:
                return False
            fh.seek(size - 8 - 29)
            tail = fh.read()
    except OSError:
        return False
    return tail[-8:] == MAGIC and tail[0] == 0x02


def _records(path: str):
    """Yield the file's records in order; the last item is ``("end", error_or_empty)``."""
    from mcap.stream_reader import StreamReader
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, record_size_limit=1 << 30).records:
                yield rec
            yield ("end", "")
        except Exception as exc:   # noqa: BLE001 - a cut-short tail ends the reading, it is not fatal
            yield ("end", f"{type(exc).__name__}: {exc}".strip())


def read_flight(path: str | Path, *, scene: bool = False) -> Flight:
    """Read a flight log of either format.  ``scene``: also keep the raw messages of the scene and
    camera channels (for ``liva-fsw log plot``).  Raises OSError when the file cannot be opened and
    ValueError when it is not a flight log."""
    from mcap.records import Channel, Message, Metadata, Schema

    path = str(path)
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head != MAGIC:
        raise ValueError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    fl = Flight(path=path)
    schemas: dict[int, object] = {}
    chans: dict[int, tuple] = {}
    payloads: dict[str, list] = {}
    times: dict[str, list] = {}
    for rec in _records(path):
        if isinstance(rec, tuple):
            fl.error = rec[1]
            fl.truncated = bool(rec[1])
            break
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            sc = schemas.get(rec.schema_id)
            chans[rec.id] = (rec.topic, sc, rec.message_encoding)
            fl.schemas[rec.topic] = sc
            fl.channels.setdefault(rec.topic, {"schema": sc.name if sc else "", "schema_encoding": sc.encoding if sc else "",
                                               "encoding": rec.message_encoding, "messages": 0, "bytes": 0})
            payloads.setdefault(rec.topic, [])
            times.setdefault(rec.topic, [])
        elif isinstance(rec, Metadata):
            fl.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Message):
            c = chans.get(rec.channel_id)
            if c is None:
                continue
            topic = c[0]
            info = fl.channels[topic]
            info["messages"] += 1
            info["bytes"] += len(rec.data)
            payloads[topic].append(rec.data)
            times[topic].append(rec.log_time)
    all_t = [v for ts in times.values() for v in (ts[:1] + ts[-1:])] if times else []
    if all_t:
        fl.t_first = min(min(ts) for ts in times.values() if ts) * 1e-9
        fl.t_last = max(max(ts) for ts in times.values() if ts) * 1e-9
    if "/liva/tick" in fl.channels:
        from liva_fsw.app.flightlog import _read_json_log
        fl.format = "liva-json-1"
        fl.legacy = _read_json_log(path)
        fl.events = [{"t": e["timestamp"]["sec"] + e["timestamp"]["nsec"] * 1e-9, "level": e.get("level", 2),
                      "message": e.get("message", ""), "name": e.get("name", "")} for e in fl.legacy.events]
        return fl
    fmt = fl.metadata.get("liva.log", {}).get("format", "")
    if not fl.channels and fl.truncated:
        fl.format = "unknown (cut short before any channel)"
        return fl
    if not fmt and "/liva/control" not in fl.channels:
        raise ValueError(f"{path}: an MCAP file, but not a liva-fsw flight log (channels: "
                         f"{', '.join(sorted(fl.channels)) or 'none'})")
    fl.format = fmt or "liva-typed-1"
    for topic, attr in (("/liva/control", "control"), ("/liva/state", "state"), ("/liva/timing", "timing"),
                        ("/liva/metrics", "metrics")):
        if topic not in payloads:
            continue
        sc = fl.schemas.get(topic)
        T = _CUSTOM_BY_NAME.get(sc.name if sc else "")
        if T is None:
            raise ValueError(f"{path}: channel {topic} has schema {sc.name if sc else None!r}, not one of this version's")
        order = np.argsort(np.asarray(times[topic], dtype=np.int64), kind="stable")
        data = [payloads[topic][i] for i in order]
        if sc.data.decode(errors="replace") == T.schema_text:
            setattr(fl, attr, T.decode(data))
        else:                       # another version's layout: decode by the file's own schema
            setattr(fl, attr, _conform(parse_schema(sc.name, sc.data.decode()).decode(data), T))
        setattr(fl, attr + "_t", np.asarray(times[topic], dtype=np.int64)[order] * 1e-9)
    if "/liva/events" in payloads:
        dec = _protobuf_decoder(fl.schemas["/liva/events"])
        for t_ns, data in sorted(zip(times["/liva/events"], payloads["/liva/events"]), key=lambda p: p[0]):
            m = dec(data)
            fl.events.append({"t": t_ns * 1e-9, "level": int(m.level), "message": m.message, "name": m.name})
    if scene:
        for topic in payloads:
            if topic.startswith("/liva/scene") or topic.startswith("/liva/camera") or topic == "/tf":
                fl.raw[topic] = sorted(zip((t * 1e-9 for t in times[topic]), payloads[topic]), key=lambda p: p[0])
    return fl


def _conform(a: np.ndarray, T) -> np.ndarray:
    """Records of another layout as this version's: common fields copied, missing ones NaN/0."""
    out = T.empty(len(a))
    for name in T.dtype.names:
        if name in a.dtype.names and a.dtype[name].shape == T.dtype[name].shape:
            out[name] = a[name]
    return out


def _protobuf_decoder(schema):
    from mcap_protobuf.decoder import DecoderFactory
    dec = DecoderFactory().decoder_for("protobuf", schema)
    if dec is None:
        raise ValueError(f"no protobuf decoder for schema {schema.name if schema else None}")
    return dec


def decode_raw(fl: Flight, topic: str):
    """The protobuf messages of a scene/camera channel: [(t, message)]."""
    dec = _protobuf_decoder(fl.schemas[topic])
    return [(t, dec(d)) for t, d in fl.raw.get(topic, [])]


def mode_names(codes) -> np.ndarray:
    return np.array([MODES[c] if c < len(MODES) else "?" for c in np.asarray(codes, int)])


def action_names(codes) -> np.ndarray:
    return np.array([ACTIONS[c] if c < len(ACTIONS) else "?" for c in np.asarray(codes, int)])


# ---- recovery --------------------------------------------------------------------------------------

@dataclass
class Recovered:
    src: str
    dst: str
    truncated: bool
    error: str
    messages: int


def recover(src: str | Path, dst: str | Path) -> Recovered:
    """Rewrite a (possibly cut-short) MCAP file as a complete, indexed one: every schema, channel,
    message, metadata and attachment record up to the last complete chunk."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src, dst = str(src), str(dst)
    if os.path.abspath(src) == os.path.abspath(dst):
        raise ValueError("recover: the output must be another file")
    n = 0
    err = ""
    with open(dst, "wb") as out:
        w = Writer(out, chunk_size=4 << 20, compression=CompressionType.ZSTD)
        w.start(profile="", library="liva-fsw recover")
        smap: dict[int, int] = {}
        cmap: dict[int, int] = {}
        for rec in _records(src):
            if isinstance(rec, tuple):
                err = rec[1]
                break
            if isinstance(rec, Schema) and rec.id not in smap:
                smap[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in cmap:
                cmap[rec.id] = w.register_channel(rec.topic, rec.message_encoding, smap.get(rec.schema_id, 0),
                                                  dict(rec.metadata))
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif isinstance(rec, Message) and rec.channel_id in cmap:
                w.add_message(cmap[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                n += 1
        w.finish()
        out.flush()
        os.fsync(out.fileno())
    return Recovered(src, dst, bool(err), err, n)


def recover_in_place(path: str | Path) -> Recovered:
    """Recover a cut-short log into the same name (written beside it, then renamed over it)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".recovering")
    r = recover(path, tmp)
    os.replace(tmp, path)
    return Recovered(str(path), str(path), r.truncated, r.error, r.messages)


def recover_dir(directory: str | Path) -> list[Recovered]:
    """Recover every cut-short ``*.mcap`` of ``directory`` in place (what the daemon does at start)."""
    out = []
    d = Path(directory)
    if not d.is_dir():
        return out
    import fcntl
    for p in sorted(d.glob("*.mcap")):
        if p.stat().st_size >= 8 and not is_complete(p):
            try:
                with open(p, "rb") as fh:
                    if fh.read(8) != MAGIC:
                        continue
                    try:                  # a writer holds its log locked: that one is not cut, it is in use
                        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except BlockingIOError:
                        continue
                    out.append(recover_in_place(p))
            except (OSError, ValueError) as exc:
                out.append(Recovered(str(p), "", True, f"recovery failed: {exc}", 0))
    return out
