"""The live view with a real client: a WebSocket client speaking the Foxglove protocol connects to
the daemon's server (foxglove-sdk), takes the advertised channels with their schemas, subscribes to
all of them and decodes messages of each one from those schemas alone (protobuf through
mcap-protobuf-support, CDR through mcap-ros2-support); the remote-access policy holds (nothing
listens beyond loopback unless remote access is enabled); the shipped layout is the one the code
builds; a log replays over the same protocol.

Protocol note: foxglove-sdk's server negotiates the subprotocol ``foxglove.sdk.v1``, the name
Foxglove gives the ``foxglove.websocket.v1`` protocol since its SDK (same messages; the server
refuses the old name).  The client offers both and the framing checked here is the v1 spec's:
JSON ``serverInfo``/``advertise``/``subscribe`` text frames, binary ``0x01`` message-data frames
(uint32 subscription id, uint64 log time, payload) and ``0x02`` time frames.
"""
from __future__ import annotations

import base64
import dataclasses
import json
import struct
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from liva_fsw.app.daemon import Daemon, run_daemon
from liva_fsw.app.daemon.config import load_daemon_config
from liva_fsw.core.config import ConfigError, data_path
from liva_fsw.sim.backend import SimBackend
from polling import wait_until

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


class FoxgloveClient:
    """A minimal client of the Foxglove WebSocket protocol (v1 framing)."""

    def __init__(self, url: str):
        from websockets.sync.client import connect
        self.ws = connect(url, subprotocols=SUBPROTOCOLS, max_size=None, compression=None, open_timeout=10,
                          ping_interval=None).__enter__()
        self.server_info = None
        self.channels: dict[int, dict] = {}
        self.by_sub: dict[int, int] = {}
        self.messages: dict[str, list] = {}
        self.times: list[int] = []

    def pump(self, timeout: float = 0.2) -> None:
        try:
            m = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return
        if isinstance(m, str):
            j = json.loads(m)
            if j["op"] == "serverInfo":
                self.server_info = j
            elif j["op"] == "advertise":
                for c in j["channels"]:
                    self.channels[c["id"]] = c
            elif j["op"] == "unadvertise":
                for cid in j["channelIds"]:
                    self.channels.pop(cid, None)
            return
        op = m[0]
        if op == 0x01:
            sub, t_ns = struct.unpack_from("<IQ", m, 1)
            ch = self.channels[self.by_sub[sub]]
            self.messages.setdefault(ch["topic"], []).append((t_ns, bytes(m[13:])))
        elif op == 0x02:
            self.times.append(struct.unpack_from("<Q", m, 1)[0])

    def subscribe_all(self) -> None:
        subs = []
        for cid in self.channels:
            if cid not in self.by_sub.values():
                sid = len(self.by_sub) + 1
                self.by_sub[sid] = cid
                subs.append({"id": sid, "channelId": cid})
        if subs:
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def decoder(self, topic: str):
        """A decoder built from the advertised schema only."""
        from mcap.records import Schema
        ch = next(c for c in self.channels.values() if c["topic"] == topic)
        enc = ch.get("schemaEncoding")
        data = base64.b64decode(ch["schema"]) if enc == "protobuf" else ch["schema"].encode()
        schema = Schema(id=ch["id"], name=ch["schemaName"], encoding=enc, data=data)
        if ch["encoding"] == "cdr":
            from mcap_ros2.decoder import DecoderFactory
        else:
            from mcap_protobuf.decoder import DecoderFactory
        dec = DecoderFactory().decoder_for(ch["encoding"], schema)
        assert dec is not None, (topic, ch["encoding"], enc)
        return dec

    def close(self) -> None:
        self.ws.close()


def _camera_config(tmp_path: Path, duration: float = 30.0):
    """The simulated camera and the real pose mapper as position source.  Rendering and solving
    share this machine's 2 cores with everything else: 2 frames a second, and a stale-position
    threshold that a late frame does not trip (this test is about the view, not the tracking)."""
    cfg = load_daemon_config(None)
    pos = dataclasses.replace(cfg.position, name="camera-sim", options={"fps": 2.0, "latency_s": 0.05})
    fs = dict(cfg.failsafes)
    fs["stale_position"] = dataclasses.replace(fs["stale_position"], threshold=5.0)
    return cfg.with_(position=pos, failsafes=fs, mission=dataclasses.replace(cfg.mission, duration_s=duration, trajectory="hold"),
                     telemetry=dataclasses.replace(cfg.telemetry, enabled=False),
                     live=dataclasses.replace(cfg.live, port=0, image_rate_hz=5.0),
                     log=dataclasses.replace(cfg.log, dir=str(tmp_path), fsync=False),
                     sim=dataclasses.replace(cfg.sim, clock="realtime", auto_arm=False, exit_when_done=False))


@pytest.mark.realtime
@pytest.mark.e2e
def test_client_subscribes_and_decodes_every_channel(tmp_path):
    cfg = _camera_config(tmp_path)
    d = Daemon(cfg, backend=SimBackend(cfg), log_path=tmp_path / "flight.mcap", quiet=True)
    th = threading.Thread(target=run_daemon, args=(d,), daemon=True)
    th.start()
    client = None
    try:
        assert wait_until(lambda: d.ready and d.live_url, 120), "the daemon never became ready"
        assert d.live_url.startswith("ws://127.0.0.1:")
        client = FoxgloveClient(d.live_url)
        assert client.ws.subprotocol in SUBPROTOCOLS
        t_end = time.monotonic() + 20
        while len(client.channels) < 12 and time.monotonic() < t_end:
            client.pump()
        assert client.server_info is not None and "time" in client.server_info["capabilities"]
        topics = {c["topic"] for c in client.channels.values()}
        assert topics == {"/liva/control", "/liva/state", "/liva/timing", "/liva/metrics", "/liva/events", "/tf",
                          "/liva/scene/pool", "/liva/scene/reference_path", "/liva/scene/flown_path",
                          "/liva/camera/image", "/liva/camera/annotations", "/liva/camera/calibration"}
        client.subscribe_all()
        # let the subscription land (the server has no acknowledgement): wait for a control tick
        t_end = time.monotonic() + 30
        while "/liva/control" not in client.messages and time.monotonic() < t_end:
            client.pump()
        t_end = time.monotonic() + 60
        while not d.health(d.clock.now())[0] and time.monotonic() < t_end:
            client.pump()
        assert d.health(d.clock.now())[0], d.health(d.clock.now())
        for name, req in (("arm", {}), ("start", {"trajectory": "hold", "duration_s": 30})):
            # the in-process way (Daemon.command's): run between two ticks on the control thread
            fut = d.between_ticks(lambda n=name, r=req: d._run_command(n, r, validated=False))
            assert fut is not None and fut.result(timeout=60)
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end and not topics <= {k for k, v in client.messages.items() if v}:
            client.pump()
        missing = topics - set(client.messages)
        assert not missing, f"no message on {missing}"
        decoded = {topic: client.decoder(topic)(msgs[-1][1]) for topic, msgs in client.messages.items()}
    finally:
        if client is not None:
            client.close()
        if d._loop is not None:
            d._loop.call_soon_threadsafe(d.request_stop, "test done")
        th.join(60)
    assert not th.is_alive() and d.exit_code == 0
    ctl = decoded["/liva/control"]
    assert len(ctl.f_hat) == 6 and np.all(np.isfinite(ctl.thrust_n)) and 1000 < min(ctl.pwm_us) <= max(ctl.pwm_us) < 2000
    st = decoded["/liva/state"]
    assert st.mode in (2, 3) and np.all(np.isfinite(st.eta_hat)) and np.all(np.isfinite(st.eta_true))
    assert decoded["/liva/timing"].rate_hz > 0
    assert decoded["/liva/metrics"].mission == 1
    assert any("mission" in decoder_msg for decoder_msg in
               [client.decoder("/liva/events")(m).message for _, m in client.messages["/liva/events"]])
    frames = {t.child_frame_id for t in decoded["/tf"].transforms}
    assert {"pool_ned", "liva", "liva_true", "camera"} <= frames
    assert {e.id for e in decoded["/liva/scene/pool"].entities} == {"pool", "markers"}
    assert decoded["/liva/scene/reference_path"].entities[0].id == "reference"
    import cv2
    img = decoded["/liva/camera/image"]
    pix = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.format == "jpeg" and pix.shape[:2] == (480, 640)
    ann = decoded["/liva/camera/annotations"]
    assert any(t.text.startswith(("FIX", "NO FIX")) for t in ann.texts)
    cal = decoded["/liva/camera/calibration"]
    assert cal.width == 640 and len(cal.K) == 9
    # times go forward; the server's clock is the daemon's
    t_ctl = [t for t, _ in client.messages["/liva/control"]]
    assert all(b > a for a, b in zip(t_ctl, t_ctl[1:]))
    assert client.times
    # the log written beside it has the camera channels, and `log plot` renders them
    from liva_fsw.app.log.reader import read_flight
    fl = read_flight(tmp_path / "flight.mcap", scene=True)
    assert fl.channels["/liva/camera/image"]["messages"] > 0
    from liva_fsw.app import plots_scene
    pngs = [p.name for p in plots_scene.render_all(fl, tmp_path)]
    assert "camera.png" in pngs and "scene_pool.png" in pngs


def _listening(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} write them) listening on ``port``."""
    out = set()
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(f).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            parts = ln.split()
            addr, p = parts[1].split(":")
            if int(p, 16) == port and parts[3] == "0A":
                out.add(addr)
    return out


def _config_with(tmp_path, **sections) -> Path:
    doc = tomllib.loads(Path(data_path("daemon_sim.toml")).read_text())
    for sec, kv in sections.items():
        doc.setdefault(sec, {}).update(kv)
    p = tmp_path / "daemon.toml"
    p.write_text(tomli_w.dumps(doc))
    return p


def test_remote_policy_refuses_a_non_loopback_host(tmp_path):
    for host in ("0.0.0.0", "192.0.2.7", "::"):
        p = _config_with(tmp_path, live={"host": host})
        with pytest.raises(ConfigError) as err:
            load_daemon_config(p)
        assert "live.host" in str(err.value) and "allow_remote" in str(err.value)
    for host in ("127.0.0.1", "::1", "localhost"):
        assert load_daemon_config(_config_with(tmp_path, live={"host": host})).live.host == host
    p = _config_with(tmp_path, live={"host": "0.0.0.0"}, telemetry={"allow_remote": True})
    assert load_daemon_config(p).live.host == "0.0.0.0"


def test_default_server_listens_on_loopback_only_and_remote_only_when_enabled():
    from liva_fsw.app.log.recorder import LiveSink, SinkRates
    cfg = load_daemon_config(None)
    s = LiveSink(SinkRates(), host=cfg.live.host, port=0)
    try:
        addrs = _listening(s.port)
        assert addrs == {"0100007F"}, addrs             # 127.0.0.1 and nothing else
    finally:
        s.close()
    assert wait_until(lambda: not _listening(s.port), 5)
    # remote access enabled: the same code binds the wildcard address (no traffic is sent to it)
    s = LiveSink(SinkRates(), host="0.0.0.0", port=0)
    try:
        assert _listening(s.port) == {"00000000"}
    finally:
        s.close()


def test_shipped_layout_is_the_built_one_and_names_real_topics():
    from liva_fsw.app.live import layout_json, layout_path
    from liva_fsw.app.log import recorder
    shipped = layout_path().read_text()
    assert shipped == layout_json(), "regenerate liva_fsw/data/foxglove/liva-operator.json from build_layout()"
    topics = {v for k, v in vars(recorder).items() if k.startswith("TOPIC_")}
    used = set()

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                if isinstance(k, str) and k.startswith("/"):
                    used.add(k)
                walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)
        elif isinstance(o, str) and o.startswith("/"):
            used.add(o.split(".")[0].split("[")[0])
    walk(json.loads(shipped))
    assert used and used <= topics, used - topics


@pytest.mark.realtime
def test_a_log_replays_over_the_protocol(tmp_path):
    from test_log_recorder import _write

    from liva_fsw.app.live import LogReplay
    p = tmp_path / "f.mcap"
    _write(p, n=600)
    rp = LogReplay(p, port=0, speed=5.0)
    client = None
    try:
        client = FoxgloveClient(rp.url)
        t_end = time.monotonic() + 10
        while len(client.channels) < len(rp.channels) and time.monotonic() < t_end:
            client.pump()
        client.subscribe_all()
        # the protocol has no subscription acknowledgement: the replay starts once the server has
        # taken every subscription (its listener counts them)
        t_end = time.monotonic() + 10
        while rp.subscriptions < len(rp.channels) and time.monotonic() < t_end:
            client.pump()
        assert rp.subscriptions == len(rp.channels)
        th = threading.Thread(target=rp.run, daemon=True)
        th.start()
        while th.is_alive():
            client.pump(0.05)
        for _ in range(20):
            client.pump(0.05)
    finally:
        if client is not None:
            client.close()
        rp.stop()
    ctl = client.messages.get("/liva/control", [])
    assert len(ctl) == 600 and rp.sent == len(rp.messages)
    m = client.decoder("/liva/control")(ctl[-1][1])
    assert len(m.thrust_n) == 6
