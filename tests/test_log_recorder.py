"""The typed flight log (liva_fsw/app/log/): what goes in comes out, through our reader and through
the stock MCAP readers (mcap + mcap-ros2-support + mcap-protobuf-support, decoding every channel
from the schemas in the file); cut-short files read and recover; rotation and the size cap; the
first log format still reads (fixtures written by the old writer); the in-flight metrics equal
the paper's formulas."""
from __future__ import annotations

import json
import math
import os
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from liva_fsw.app.daemon.flight_metrics import MissionMetrics
from liva_fsw.app.log.reader import is_complete, read_flight, recover, recover_dir
from liva_fsw.app.log.recorder import (TOPIC_CONTROL, TOPIC_EVENTS, TOPIC_STATE, McapSink, Recorder, SceneSetup,
                                       SinkRates)
from liva_fsw.app.log.schemas import CONTROL, STATE
from liva_fsw.core.metrics import paper_metrics
from polling import wait_until

DATA = Path(__file__).parent / "data" / "legacy_logs"


def _out(k: int):
    rng = np.random.default_rng(k)
    return SimpleNamespace(ok=True, eta_hat=rng.normal(size=6), eta_dot_hat=rng.normal(size=6), e=rng.normal(size=6),
                           F_hat=rng.normal(size=6), u=rng.normal(size=6), tau_c=rng.normal(size=6),
                           thrust_n=rng.normal(size=6) * 10, pwm_us=np.full(6, 1500.0),
                           saturated=np.array([k % 2 == 0, False, False, False, False, k % 3 == 0]))


class _Ref:
    def eval(self, t):
        return np.array([[0.5 * math.sin(0.2 * t), 0.3 * t / 10, 0.5, 0, 0, 0.1 * t], [0.0] * 6, [0.0] * 6])


def _tick(k: int, dt=1e-3, mode="mission"):
    t = 1.0 + k * dt
    out = _out(k)
    ref = np.stack([np.full(6, 0.01 * k), np.full(6, 0.5), np.zeros(6)])
    pwm = 1500.0 + 100 * np.sin(np.arange(6) + k)
    return (t, k * dt, mode, "", out.eta_hat + 0.001, out, ref, pwm, pwm + 1.0, 0.002, 0.01,
            50e-6 + 1e-7 * k, 3e-6 * (k % 5), out.eta_hat - 0.002, k // 100, k // 1000)


def _write(path, n=3000, *, rates=SinkRates(), **sink_kw):
    from liva_fsw.drivers.camera_model import load_camera
    from liva_fsw.drivers.pool_map import load_map
    sink = McapSink(path, rates, fsync=False, metadata={"controller": "hybrid", "control_rate_hz": 1000.0,
                                                        "K_T": json.dumps([40.0] * 6)}, **sink_kw)
    rec = Recorder([sink], SceneSetup(load_map(None), load_camera(None)), control_rate_hz=1000.0,
                   block_when_full=True, flush_interval_s=0.05)
    rec.mission(1.0, _Ref(), 10.0)
    mm = MissionMetrics(1, np.full(6, 40.0), 1000.0, truth=True)
    ticks = []
    for k in range(n):
        it = _tick(k)
        ticks.append(it)
        rec.tick(it)
        mm.add(it[1], it[13], it[6][0], it[5].thrust_n)
        if k % 1000 == 999:
            rec.metrics(it[0], mm)
    mm.end(True)
    rec.metrics(ticks[-1][0], mm)
    rec.event(1.5, "failsafe stale_imu triggered: test", level="warning", name="failsafe")
    # a camera frame: a real rendered image of the simulated pool camera
    from liva_fsw.drivers.frames import Frame
    img = (np.random.default_rng(0).integers(0, 255, (480, 640))).astype(np.uint8)
    rec._view_wall = -math.inf
    rec.camera_view(Frame(t=2.0, image=img), None)
    rec.close()
    return rec, sink, ticks, mm


def test_typed_log_round_trip(tmp_path):
    p = tmp_path / "f.mcap"
    rec, sink, ticks, mm = _write(p)
    assert rec.errors == 0, rec.last_error
    assert is_complete(p)
    fl = read_flight(p)
    assert fl.format == "liva-typed-1" and not fl.truncated
    assert len(fl.control) == len(ticks)
    c = fl.control
    for k in (0, 1, 1234, len(ticks) - 1):
        it = ticks[k]
        assert fl.control_t[k] == pytest.approx(it[0], abs=1e-9)
        assert np.array_equal(c["f_hat"][k], it[5].F_hat.astype(np.float32))
        assert np.array_equal(c["thrust_n"][k], it[5].thrust_n.astype(np.float32))
        assert np.array_equal(c["pwm_us"][k], np.round(it[7]).astype(np.uint16))
        assert c["compute_us"][k] == round(it[11] * 1e6) and c["late_us"][k] == round(it[12] * 1e6)
        assert c["saturated"][k] == sum(1 << i for i, s in enumerate(it[5].saturated) if s)
        assert c["mode"][k] == 3 and c["ok"][k] == 1
    # state decimated to 100 Hz, every field from the tick it was taken from
    assert len(fl.state) == pytest.approx(len(ticks) / 10, abs=2)
    s0 = fl.state[5]
    k = int(round((fl.state_t[5] - 1.0) / 1e-3))
    assert np.array_equal(s0["eta_hat"], ticks[k][5].eta_hat.astype(np.float32))
    assert np.array_equal(s0["r"], ticks[k][6][0].astype(np.float32))
    assert np.array_equal(s0["eta_true"], ticks[k][13].astype(np.float32))
    assert s0["log_ok"] == 1
    # metrics: the final record is the accumulator's
    final = fl.metrics[fl.metrics["final"] == 1][-1]
    want = mm.result()
    assert final["iae"][0] == pytest.approx(want["iae"]["x"]) and final["ivci"] == pytest.approx(want["ivci"])
    assert [e["message"] for e in fl.events] == ["failsafe stale_imu triggered: test"]
    assert fl.events[0]["level"] == 3


def test_stock_readers_decode_every_channel(tmp_path):
    """mcap's own reader with the stock ROS 2 (CDR) and protobuf decoders: every channel decodes,
    with the schema carried in the file."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
    from mcap_ros2.decoder import DecoderFactory as CdrDecoders

    p = tmp_path / "f.mcap"
    _, _, ticks, _ = _write(p, n=1500)
    seen: Counter = Counter()
    first = {}
    with open(p, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[CdrDecoders(), ProtobufDecoders()])
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            seen[channel.topic] += 1
            first.setdefault(channel.topic, (schema, decoded))
    assert set(seen) == topics, topics - set(seen)
    assert topics >= {"/liva/control", "/liva/state", "/liva/timing", "/liva/metrics", "/liva/events", "/tf",
                      "/liva/scene/pool", "/liva/scene/reference_path", "/liva/scene/flown_path",
                      "/liva/camera/image", "/liva/camera/annotations", "/liva/camera/calibration"}
    assert seen["/liva/control"] == len(ticks)
    schema, ctl = first["/liva/control"]
    assert schema.name == "liva_msgs/msg/ControlTick" and schema.encoding == "ros2msg"
    assert list(ctl.f_hat) == pytest.approx(list(ticks[0][5].F_hat), rel=1e-6)
    assert ctl.mode == ctl.MODE_MISSION if hasattr(ctl, "MODE_MISSION") else ctl.mode == 3
    schema, tfs = first["/tf"]
    assert schema.name == "foxglove.FrameTransforms"
    frames = {(t.parent_frame_id, t.child_frame_id) for t in tfs.transforms}
    assert {("pool", "pool_ned"), ("pool_ned", "liva"), ("pool_ned", "liva_true"), ("liva", "camera")} <= frames
    _, pool = first["/liva/scene/pool"]
    assert {e.id for e in pool.entities} == {"pool", "markers"}
    _, img = first["/liva/camera/image"]
    assert img.format == "jpeg" and img.data[:2] == b"\xff\xd8"
    _, ann = first["/liva/camera/annotations"]
    assert any("pose-mapper" in t.text or "FIX" in t.text for t in ann.texts)
    _, ev = first["/liva/events"]
    assert ev.message.startswith("failsafe stale_imu")


def test_schema_text_is_the_packed_layout():
    """A record packed as the writer packs it decodes field by field with the stock ROS 2 CDR
    decoder reading only the schema text."""
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    for T in (CONTROL, STATE):
        rec = T.empty()
        vals = {}
        for i, (name, ftype, count, _c) in enumerate(T.fields):
            v = (np.arange(count) + i + 0.25) if count else i + 0.25
            if not ftype.startswith("float"):
                v = np.asarray(v).astype(int) % 200
            rec[name] = v
            vals[name] = rec[name][0]
        dec = DecoderFactory().decoder_for("cdr", Schema(id=1, name=T.name, encoding="ros2msg", data=T.schema_text.encode()))
        m = dec(T.encode(rec[0]))
        for name, v in vals.items():
            assert np.allclose(np.asarray(getattr(m, name), float), np.asarray(v, float)), (T.name, name)


def test_cut_short_log_reads_and_recovers(tmp_path):
    from mcap.reader import make_reader
    p = tmp_path / "f.mcap"
    _, _, ticks, _ = _write(p, n=4000)
    data = p.read_bytes()
    for frac in (0.3, 0.6, 0.95):
        q = tmp_path / f"cut{frac}.mcap"
        q.write_bytes(data[: int(len(data) * frac)])
        assert not is_complete(q)
        fl = read_flight(q)
        assert fl.truncated and fl.error
        n = len(fl.control)
        assert 0 < n <= len(ticks) and (n < len(ticks) or frac > 0.9)   # 95 %: maybe only the summary is gone
        assert np.allclose(fl.control_t, [it[0] for it in ticks[:n]])      # a prefix, in order
        assert "liva-fsw log recover" in fl.describe_cut()
        out = tmp_path / f"fixed{frac}.mcap"
        r = recover(q, out)
        assert r.truncated and r.messages > 0
        with open(out, "rb") as fh:
            reader = make_reader(fh)
            assert reader.get_summary() is not None
            assert sum(1 for _ in reader.iter_messages(topics=[TOPIC_CONTROL])) == n
    # in place, for a whole directory (what the daemon does at start-up); complete files untouched
    before = p.stat().st_mtime_ns
    done = recover_dir(tmp_path)
    assert {Path(r.src).name for r in done} == {"cut0.3.mcap", "cut0.6.mcap", "cut0.95.mcap"}
    assert all(is_complete(tmp_path / f"cut{f}.mcap") for f in (0.3, 0.6, 0.95))
    assert p.stat().st_mtime_ns == before
    assert recover_dir(tmp_path) == []


def test_rotation_parts_stand_alone_and_keep_cap(tmp_path):
    old = tmp_path / "old-flight.mcap"
    old.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 300_000)          # an older log of the directory
    os.utime(old, (1, 1))
    p = tmp_path / "f.mcap"
    _, sink, ticks, _ = _write(p, n=6000, rotate_mb=0.05, keep_mb=0.25)
    parts = [Path(f) for f in sink.health.files]
    assert len(parts) >= 3 and parts[0] == p and parts[1].name == "f.2.mcap"
    assert not old.exists()                                        # the cap deleted the oldest other log
    total = 0
    for part in parts:
        assert is_complete(part)
        fl = read_flight(part)
        assert fl.metadata["liva.log"]["format"] == "liva-typed-1"
        assert fl.config["controller"] == "hybrid"
        assert fl.channels["/liva/scene/pool"]["messages"] >= 1     # each part opens with its scene
        assert fl.channels["/liva/scene/reference_path"]["messages"] >= 1
        total += len(fl.control)
    assert total == len(ticks)


def test_handoff_never_blocks_on_a_stalled_sink(tmp_path):
    """A sink that stalls (a disk that hangs) fills the bounded queue; tick() keeps returning at
    once and counts what it could not keep."""
    p = tmp_path / "f.mcap"
    sink = McapSink(p, SinkRates(), fsync=False)
    gate = {"open": False}
    real_log = sink.log

    def stalled(topic, data, ns):
        while not gate["open"]:
            time.sleep(0.001)
        real_log(topic, data, ns)
    sink.log = stalled
    rec = Recorder([sink], SceneSetup(), control_rate_hz=1000.0, queue_s=1.0, block_when_full=False)
    for k in range(5000):
        rec.tick(_tick(k))
    assert rec.dropped >= 5000 - rec.max_queue - 1 and rec.dropped > 0
    gate["open"] = True
    rec.close()
    fl = read_flight(p)
    assert len(fl.control) + rec.dropped == 5000
    assert fl.timing["log_dropped"][-1] <= rec.dropped if len(fl.timing) else True


def test_first_format_fixtures_still_read():
    """Logs written by the first (JSON) writer: metrics as that code computed them, cut-short one too."""
    from liva_fsw.app.cli.log import flight_metrics
    want = json.loads((DATA / "legacy_r1_100hz.metrics.json").read_text())
    got = flight_metrics(DATA / "legacy_r1_100hz.mcap")
    assert got["format"] == "liva-json-1" and not got["truncated"]
    for key in ("iae", "itae"):
        for axis, v in want[key].items():
            assert got[key][axis] == pytest.approx(v, rel=1e-12)
    assert got["isci"] == pytest.approx(want["isci"], rel=1e-12)
    assert got["ivci"] == pytest.approx(want["ivci"], rel=1e-12)
    cut = flight_metrics(DATA / "legacy_r1_100hz_cut.mcap")
    assert cut["truncated"] and 0 < cut["mission_s"] < want["mission_s"]
    fl = read_flight(DATA / "legacy_r1_100hz_cut.mcap")
    assert fl.truncated and fl.legacy is not None and fl.events


def test_in_flight_metrics_equal_the_paper_formulas():
    rng = np.random.default_rng(3)
    n, dt = 4000, 1e-3
    t = 0.7 + np.arange(n) * dt
    eta, r, th = rng.normal(size=(n, 6)), rng.normal(size=(n, 6)), rng.normal(size=(n, 6)) * 20
    eta[:, 3:] += 6.0                       # angle errors near 2 pi are wrapped
    kt = np.array([40.0, 40.0, 35.0, 35.0, 40.0, 40.0])
    m = MissionMetrics(1, kt, 1000.0, truth=True)
    for k in range(n):
        m.add(t[k], eta[k], r[k], th[k])
    got, want = m.result(), paper_metrics(t - t[0], eta, r, th / kt)
    for key in ("iae", "itae"):
        for axis in want[key]:
            assert got[key][axis] == pytest.approx(want[key][axis], rel=1e-12)
    assert got["isci"] == pytest.approx(want["isci"], rel=1e-12)
    assert got["ivci"] == pytest.approx(want["ivci"], rel=1e-12)
    assert got["mission_s"] == pytest.approx(n * dt)


def test_events_and_state_reach_the_log_when_the_live_server_is_unwatched(tmp_path):
    """The live sink encodes only for subscribed channels: with nobody watching it costs nothing
    and the log still gets everything."""
    from liva_fsw.app.log.recorder import LiveSink
    p = tmp_path / "f.mcap"
    live = LiveSink(SinkRates(), host="127.0.0.1", port=0)
    sink = McapSink(p, SinkRates(), fsync=False)
    rec = Recorder([sink, live], SceneSetup(), control_rate_hz=1000.0, block_when_full=True)
    assert not any(live.wants(t) for t in (TOPIC_CONTROL, TOPIC_STATE, TOPIC_EVENTS))
    for k in range(500):
        rec.tick(_tick(k))
    rec.event(1.2, "hello")
    assert wait_until(lambda: not rec._ticks, 10)
    rec.close()
    fl = read_flight(p)
    assert len(fl.control) == 500 and fl.events[0]["message"] == "hello"


def test_a_log_of_another_layout_is_decoded_by_its_own_schema(tmp_path):
    """A later version adds a field (say, a PWM chatter figure in FlightMetrics): a log written
    with that layout still reads, by the schema in the file; the known fields keep their values."""
    import foxglove
    from liva_fsw.app.log.schemas import METRICS, CdrType
    newer = CdrType(METRICS.name, "newer", METRICS.fields[:6] + (("pwm_chatter", "float64", 0, "new"),)
                    + METRICS.fields[6:], METRICS.constants)
    ctx = foxglove.Context()
    ch = foxglove.Channel("/liva/metrics", schema=foxglove.Schema(name=newer.name, encoding="ros2msg",
                                                                  data=newer.schema_text.encode()),
                          message_encoding="cdr", context=ctx)
    ctl = foxglove.Channel("/liva/control", schema=foxglove.Schema(name=CONTROL.name, encoding="ros2msg",
                                                                   data=CONTROL.schema_text.encode()),
                           message_encoding="cdr", context=ctx)
    p = tmp_path / "newer.mcap"
    w = foxglove.open_mcap(str(p), context=ctx)
    rec = newer.empty()
    rec["iae"], rec["ivci"], rec["pwm_chatter"], rec["mission"], rec["final"] = np.arange(6.0), 7.5, 0.25, 1, 1
    ch.log(newer.encode(rec[0]), log_time=10)
    ctl.log(CONTROL.encode(CONTROL.empty()[0]), log_time=10)
    w.close()
    fl = read_flight(p)
    assert list(fl.metrics["iae"][0]) == list(np.arange(6.0)) and fl.metrics["ivci"][0] == 7.5
    assert fl.metrics["final"][0] == 1


def test_recovery_leaves_a_log_in_use_alone(tmp_path):
    """Two daemons on one log directory: the second one's start-up recovery must not rewrite the
    first one's log while it is being written (it holds it locked)."""
    p = tmp_path / "live.mcap"
    sink = McapSink(p, SinkRates(), fsync=False)
    rec = Recorder([sink], SceneSetup(), control_rate_hz=1000.0, flush_interval_s=0.05)
    for k in range(200):
        rec.tick(_tick(k))
    assert wait_until(lambda: not rec._ticks and p.stat().st_size > 1000, 10)
    assert not is_complete(p)
    assert recover_dir(tmp_path) == []                 # in use: left alone
    rec.close()
    assert is_complete(p) and len(read_flight(p).control) == 200
