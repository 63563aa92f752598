"""The live view: the Foxglove WebSocket server's address, the Foxglove layout that ships with
liva-fsw, and a server that replays a flight log (a real flight, ``liva-fsw sim --log``, SITL) at
its own pace, so a replay looks like the vehicle live.

The daemon's server is started by its recorder (liva_fsw/app/log/recorder.py ``LiveSink``) on
``[live] host:port`` (127.0.0.1:8765 by default).  A host beyond loopback is refused at
configuration time unless remote access is enabled (``telemetry.allow_remote``, the one switch
for zenoh and the live view; config.py ``_live``).

Open it in Foxglove: *Open connection* -> *Foxglove WebSocket* -> the URL ``liva-fsw live url``
prints; then *Layouts* -> *Import from file* -> the file ``liva-fsw live layout`` prints.
"""
from __future__ import annotations

import threading
import time
import urllib.parse
from pathlib import Path

from liva_fsw.core.config import data_path

LAYOUT_NAME = "liva-operator.json"


def ws_url(host: str, port: int) -> str:
    h = f"[{host}]" if ":" in host else host
    return f"ws://{h}:{int(port)}"


def app_url(url: str) -> str:
    """The Foxglove web app's address that opens ``url`` as a Foxglove WebSocket data source (the
    form foxglove-sdk's ``WebSocketServer.app_url`` gives)."""
    return "https://app.foxglove.dev?" + urllib.parse.urlencode({"ds": "foxglove-websocket", "ds.url": url})


def layout_path() -> Path:
    return Path(data_path("foxglove", LAYOUT_NAME))


def build_layout():
    """The operator's layout (foxglove.layouts): the 3-D pool scene with the vehicle, the camera
    with what the pose mapper saw, plots of the six errors, F_hat, thrust per thruster and loop
    timing, the state and failsafe action over time, and the event log."""
    import foxglove.layouts as fl

    axes = ("x", "y", "z", "phi", "theta", "psi")

    def series(topic_field, labels):
        return [fl.PlotSeries(value=f"{topic_field}[{i}]", label=lab) for i, lab in enumerate(labels)]

    three = fl.ThreeDeePanel(title="Pool", config=fl.ThreeDeeConfig(
        follow_tf="liva", fixed_frame="pool", follow_mode="follow-position",
        topics={"/liva/scene/pool": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/liva/scene/reference_path": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/liva/scene/flown_path": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    image = fl.ImagePanel(title="Camera", config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        image_topic="/liva/camera/image", calibration_topic="/liva/camera/calibration",
        annotations={"/liva/camera/annotations": fl.ImageAnnotationSettings(visible=True)})))
    errors = fl.PlotPanel(title="Tracking errors e = eta_hat - r", config=fl.PlotConfig(
        paths=series("/liva/state.e", [f"e {a}" for a in axes]), show_legend=True))
    f_hat = fl.PlotPanel(title="F_hat", config=fl.PlotConfig(
        paths=series("/liva/control.f_hat", [f"F_hat {a}" for a in axes]), show_legend=True))
    thrust = fl.PlotPanel(title="Thrust per thruster [N]", config=fl.PlotConfig(
        paths=series("/liva/control.thrust_n", [f"T{i + 1}" for i in range(6)]), show_legend=True))
    pwm = fl.PlotPanel(title="PWM per thruster [us]", config=fl.PlotConfig(
        paths=series("/liva/control.pwm_us", [f"T{i + 1}" for i in range(6)]), show_legend=True))
    timing = fl.PlotPanel(title="Loop timing [us]", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value="/liva/timing.compute_p99_us", label="compute p99"),
        fl.PlotSeries(value="/liva/timing.late_p99_us", label="lateness p99"),
        fl.PlotSeries(value="/liva/timing.compute_median_us", label="compute median")], show_legend=True))
    states = fl.StateTransitionsPanel(title="State", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value="/liva/state.mode", label="mode (0 boot 1 idle 2 armed 3 mission 4 abort)"),
        fl.StateTransitionsSeries(value="/liva/state.action", label="failsafe action (0 none 1 warn 2 hold 3 surface 4 neutral)"),
        fl.StateTransitionsSeries(value="/liva/state.log_ok", label="flight log ok")]))
    log = fl.LogPanel(title="Events", config=fl.LogConfig(topic_to_render="/liva/events"))
    S, I = fl.SplitContainer, fl.SplitItem
    content = S(direction="row", items=[
        I(proportion=3, content=S(direction="column", items=[
            I(proportion=3, content=three),
            I(proportion=2, content=S(direction="row", items=[I(content=image), I(content=log)]))])),
        I(proportion=2, content=fl.TabContainer(tabs=[
            fl.TabItem(title="Tracking", content=S(direction="column", items=[
                I(content=errors), I(content=states)])),
            fl.TabItem(title="Effort", content=S(direction="column", items=[
                I(content=f_hat), I(content=thrust), I(content=pwm)])),
            fl.TabItem(title="Loop", content=S(direction="column", items=[I(content=timing)])),
        ]))])
    return fl.Layout(content=content)


def layout_json() -> str:
    import json
    return json.dumps(json.loads(build_layout().to_json()), indent=1) + "\n"


class LogReplay:
    """Serve a flight log's channels over the Foxglove WebSocket protocol at ``speed`` x real time
    (a typed log, or any MCAP file: every channel is re-advertised with its own schema)."""

    def __init__(self, path: str | Path, *, host: str = "127.0.0.1", port: int = 8765, speed: float = 1.0,
                 loop: bool = False):
        import foxglove
        from mcap.reader import make_reader
        from foxglove.websocket import Capability

        self.path = str(path)
        self.speed = float(speed)
        self.loop = bool(loop)
        self.ctx = foxglove.Context()
        with open(self.path, "rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError(f"{path}: no summary (cut short?): liva-fsw log recover {path}")
            self.channels = {}
            for cid, ch in summary.channels.items():
                sc = summary.schemas.get(ch.schema_id)
                schema = foxglove.Schema(name=sc.name, encoding=sc.encoding, data=sc.data) if sc else None
                self.channels[cid] = foxglove.Channel(ch.topic, schema=schema, message_encoding=ch.message_encoding,
                                                      context=self.ctx)
            self.messages = [(m.log_time, m.channel_id, m.data) for _s, _c, m in reader.iter_messages(log_time_order=True)]
        self.subscriptions = 0
        replay = self

        class _Listener:
            def on_subscribe(self, client, channel):
                replay.subscriptions += 1

            def on_unsubscribe(self, client, channel):
                replay.subscriptions -= 1

        self.server = foxglove.start_server(name=f"liva-fsw replay {Path(self.path).name}", host=host, port=int(port),
                                            context=self.ctx, capabilities=[Capability.Time],
                                            server_listener=_Listener())
        self.port = self.server.port
        self.url = ws_url(host, self.port)
        self._stop = threading.Event()
        self.sent = 0

    def run(self) -> None:
        if not self.messages:
            return
        while not self._stop.is_set():
            t0_log = self.messages[0][0]
            t0 = time.monotonic()
            for t_ns, cid, data in self.messages:
                if self._stop.is_set():
                    return
                due = t0 + (t_ns - t0_log) * 1e-9 / self.speed
                wait = due - time.monotonic()
                if wait > 0:
                    self._stop.wait(wait)
                self.channels[cid].log(data, log_time=t_ns)
                self.sent += 1
                if self.sent % 50 == 0:
                    self.server.broadcast_time(t_ns)
            if not self.loop:
                return

    def stop(self) -> None:
        self._stop.set()
        self.server.stop()
