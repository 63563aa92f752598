"""Telemetry and commands over zenoh.

Key space (``<id>`` is ``daemon.vehicle_id``)::

    liva/<id>/alive              liveliness token, present while the daemon runs
    liva/<id>/tm/state           mode, failsafe action, mission time, eta_hat, eta_dot_hat
    liva/<id>/tm/reference       r, r_dot, r_ddot
    liva/<id>/tm/error           e = eta_hat - r
    liva/<id>/tm/F_hat           the model-free estimate F_hat
    liva/<id>/tm/effort          u, tau_c, thrust per thruster, saturation flags
    liva/<id>/tm/pwm             commanded PWM and the PWM the board reports
    liva/<id>/tm/health          sensor ages, link, failsafe reasons, driver counters
    liva/<id>/tm/timing          loop rate, period error, compute time, overruns, skipped ticks
    liva/<id>/tm/event           state transitions, failsafe events, command results (not decimated)
    liva/<id>/cmd/<name>         commands (one queryable on cmd/*): arm, disarm, start, abort,
                                 set_gains, status

Every payload is a JSON object; the encoding says so and names the schema
(``application/json;liva.<Name>.v1``).  A command is a zenoh query whose payload is a JSON object
(or empty); the reply is ``{"ok": true, ...}`` as a normal reply, or ``{"ok": false, "error":
"why"}`` as an error reply -- and then nothing changed.  A query may carry an attachment
``{"client": "<id>", "seq": n}`` (the ground station sends one): a client's commands are applied
in the order of ``seq``; one that arrives after a later one is refused.

Commands never block the loop (liva_fsw/app/daemon/commands.py): zenoh's thread checks the size
(before reading the payload; the session itself drops messages beyond
:data:`RX_MAX_MESSAGE_BYTES`), the rate limit, parses and validates, and queues a small request;
the loop applies a few per tick; a reply thread sends the answers, in order.

The session's endpoints come from the daemon config (``[telemetry] listen/connect``, optional
JSON5 file for TLS/ACL and key overrides); by default the daemon listens on tcp/127.0.0.1 only,
multicast scouting is off, and a non-loopback endpoint is refused unless ``allow_remote`` is set.

Publishing never runs on the control loop's thread: the loop hands the newest snapshot to a
one-slot mailbox and a publisher thread serialises and sends it.
"""
from __future__ import annotations

import collections
import json
import math
import threading
import time
from typing import Any, Callable

import numpy as np

from liva_fsw.app.daemon.commands import COMMANDS, parse_request, reply_of  # noqa: F401 (parse_request: API)

SCHEMA_VERSION = "v1"
TM_TOPICS = ("state", "reference", "error", "F_hat", "effort", "pwm", "health", "timing", "event")
# the daemon's session drops any message larger than this before it reaches Python (zenoh's
# transport/link/rx/max_message_size); commands are refused above telemetry.commands.max_bytes
RX_MAX_MESSAGE_BYTES = 1 << 20
REPLY_TIMEOUT_S = 5.0


def key(vehicle_id: str, *parts: str) -> str:
    return "/".join(("liva", vehicle_id) + parts)


def encoding_for(name: str):
    import zenoh
    return zenoh.Encoding(f"application/json;liva.{name}.{SCHEMA_VERSION}")


def jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (np.floating, float)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    return v


def dumps(obj: Any) -> str:
    return json.dumps(jsonable(obj), separators=(",", ":"), allow_nan=False)


class ZenohConfigError(ValueError):
    """zenoh refused its configuration: ``key`` (None: the JSON5 file), the value, zenoh's words."""

    def __init__(self, key: str | None, value: Any, detail: str):
        self.key, self.value, self.detail = key, value, detail
        super().__init__(f"zenoh config {key or 'file'}: {detail}")


def zenoh_config(listen=(), connect=(), *, multicast_scouting: bool = False,
                 config_file: str | None = None, overrides: dict | None = None, mode: str = "peer",
                 rx_max_message_bytes: int | None = None):
    """A zenoh Config: endpoints, no multicast scouting unless asked, extra JSON5 overrides.
    A file or key zenoh refuses raises :class:`ZenohConfigError` naming it."""
    import zenoh

    def put(k, v):
        try:
            cfg.insert_json5(k, json.dumps(v))
        except Exception as exc:
            raise ZenohConfigError(k, v, str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__) from None

    if config_file:
        try:
            cfg = zenoh.Config.from_file(config_file)
        except Exception as exc:
            raise ZenohConfigError(None, config_file, f"{config_file}: {str(exc).strip() or type(exc).__name__}") from None
    else:
        cfg = zenoh.Config()
    put("mode", mode)
    put("scouting/multicast/enabled", bool(multicast_scouting))
    put("listen/endpoints", list(listen))
    put("connect/endpoints", list(connect))
    if rx_max_message_bytes:
        put("transport/link/rx/max_message_size", int(rx_max_message_bytes))
    for k, v in (overrides or {}).items():
        put(k, v)
    return cfg


class Telemetry:
    """The daemon's zenoh side.

    ``intake`` (:class:`liva_fsw.app.daemon.commands.CommandIntake`) takes the commands; the
    daemon's loop applies them.  This class only moves bytes: a query's size and attachment go to
    the intake with a way to read its payload, and the reply thread answers each query, in the
    order they came, when its future is done.
    """

    def __init__(self, vehicle_id: str, tcfg, *, intake):
        import zenoh

        self.vehicle_id = vehicle_id
        self.cfg = tcfg
        self.intake = intake
        self.session = zenoh.open(zenoh_config(
            tcfg.listen, tcfg.connect, multicast_scouting=tcfg.multicast_scouting,
            config_file=tcfg.zenoh_config_file, overrides=tcfg.zenoh,
            rx_max_message_bytes=max(RX_MAX_MESSAGE_BYTES, 4 * tcfg.commands.max_bytes)))
        self._pubs = {name: self.session.declare_publisher(key(vehicle_id, "tm", name),
                                                           encoding=encoding_for(name))
                      for name in TM_TOPICS}
        self._cmd_prefix = key(vehicle_id, "cmd") + "/"
        # one queryable for every command: zenoh delivers one client's queries to it in order
        self._queryables = [self.session.declare_queryable(key(vehicle_id, "cmd", "*"), self._on_query)]
        self._token = self.session.liveliness().declare_token(key(vehicle_id, "alive"))
        self.published = 0
        self.commands = 0
        self.refused = 0
        self.errors = 0
        self._mail: dict | None = None
        self._events: list[dict] = []
        self._cv = threading.Condition()
        self.gate = None                     # set by the daemon before it ticks (app/daemon/gate.py)
        self._stop = False
        self._replies: collections.deque = collections.deque()
        self._reply_cv = threading.Condition()
        self._thread = threading.Thread(target=self._run, name="telemetry", daemon=True)
        self._thread.start()
        self._reply_thread = threading.Thread(target=self._reply_loop, name="telemetry-replies", daemon=True)
        self._reply_thread.start()

    # ---- commands -----------------------------------------------------------------------

    def _on_query(self, query) -> None:
        """zenoh's thread: hand the query to the intake (never blocks) and queue its answer."""
        try:
            ke = str(query.key_expr)
            name = ke[len(self._cmd_prefix):] if ke.startswith(self._cmd_prefix) else ke
            zb = query.payload
            size = len(zb) if zb is not None else 0
            client, seq = "", None
            att = query.attachment
            if att is not None and len(att) <= 256:
                try:
                    meta = json.loads(att.to_bytes())
                    client = str(meta.get("client", ""))[:64]
                    seq = meta.get("seq")
                    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) else None
                except Exception:
                    client, seq = "", None
            fut = self.intake.submit(name, (lambda: zb.to_bytes()) if zb is not None else b"",
                                     size=size, client=client, seq=seq)
        except Exception:
            self.errors += 1
            try:
                query.drop()
            except Exception:
                pass
            return
        with self._reply_cv:
            self._replies.append((query, name, fut, time.monotonic() + REPLY_TIMEOUT_S))
            self._reply_cv.notify()

    def _reply_loop(self) -> None:
        while True:
            with self._reply_cv:
                while not self._replies and not self._stop:
                    self._reply_cv.wait()
                if not self._replies:
                    return
                query, name, fut, deadline = self._replies.popleft()
            ok, reply = reply_of(fut, deadline - time.monotonic())
            shown = name if name in COMMANDS else "?"
            try:
                if ok:
                    self.commands += 1
                    query.reply(self._cmd_prefix + name, dumps({"ok": True, "command": shown, **reply}),
                                encoding=encoding_for("Reply"))
                else:
                    self.refused += 1
                    query.reply_err(dumps({"ok": False, "command": shown, **reply}), encoding=encoding_for("Error"))
            except Exception:
                self.errors += 1
            finally:
                try:
                    query.drop()
                except Exception:
                    pass

    # ---- publishing (loop side: cheap) ----------------------------------------------------

    def offer(self, snapshot: dict) -> None:
        """Hand the newest decimated snapshot (topic -> dict) to the publisher thread."""
        with self._cv:
            self._mail = snapshot
            self._cv.notify()

    def offer_later(self, build) -> None:
        """Hand the newest snapshot as a function that builds it (``build() -> dict``), called on
        the publisher thread: the daemon's loop only takes the tick's values (daemon/snapshot.py)."""
        self.offer(build)

    def event(self, ev: dict) -> None:
        with self._cv:
            self._events.append(ev)
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._mail is None and not self._events and not self._stop:
                    self._cv.wait()
                mail, self._mail = self._mail, None
                events, self._events = self._events, []
                stop = self._stop
            gate = self.gate                # the daemon's DeadlineGate (app/daemon/gate.py), or None
            try:
                for ev in events:
                    if gate is not None:
                        gate.wait()
                    self._pubs["event"].put(dumps(ev))
                    self.published += 1
                if callable(mail):
                    if gate is not None:
                        gate.wait()
                    mail = mail()
                if mail:
                    for name, msg in mail.items():
                        if gate is not None:    # off the GIL across the control loop's deadlines
                            gate.wait()
                        self._pubs[name].put(dumps(msg))
                        self.published += 1
            except Exception:
                self.errors += 1
            if stop:
                return

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        with self._reply_cv:
            self._reply_cv.notify()
        self._thread.join(5.0)
        self._reply_thread.join(REPLY_TIMEOUT_S + 1.0)
        try:
            self._token.undeclare()
        except Exception:
            pass
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception:
                pass
        self.session.close()


class GroundStation:
    """The operator's side (``liva-fsw gcs``, and the tests): commands, telemetry, presence."""

    def __init__(self, vehicle_id: str, connect=("tcp/127.0.0.1:7447",), *, listen=(),
                 config_file: str | None = None, overrides: dict | None = None):
        import zenoh

        self.vehicle_id = vehicle_id
        self.session = zenoh.open(zenoh_config(listen, connect, config_file=config_file,
                                               overrides=overrides))
        self.client_id = str(self.session.zid())
        self._seq = 0
        self._seq_lock = threading.Lock()
        self._subs: list = []

    def _attachment(self) -> str:
        with self._seq_lock:
            self._seq += 1
            return json.dumps({"client": self.client_id, "seq": self._seq})

    @staticmethod
    def _body(payload: Any):
        if isinstance(payload, (dict, list)):
            return json.dumps(payload)
        return "" if payload is None else payload

    def request_async(self, name: str, payload: Any = None, callback: Callable[[bool, dict], None] | None = None,
                      *, timeout: float = 5.0) -> None:
        """Send one command without waiting (numbered like :meth:`request`); ``callback(ok, reply)``
        on zenoh's thread when the reply comes."""
        def cb(r):
            if callback is None:
                return
            try:
                if r.ok is not None:
                    callback(True, json.loads(r.ok.payload.to_string()))
                else:
                    callback(False, json.loads(r.err.payload.to_string()))
            except Exception:
                pass
        self.session.get(key(self.vehicle_id, "cmd", name), cb, payload=self._body(payload),
                         attachment=self._attachment(), timeout=timeout)

    def request(self, name: str, payload: Any = None, *, timeout: float = 5.0) -> tuple[bool, dict]:
        """Send one command; (ok, reply).  ``payload`` may be a dict (sent as JSON) or raw bytes/str."""
        replies = list(self.session.get(key(self.vehicle_id, "cmd", name), payload=self._body(payload),
                                        attachment=self._attachment(), timeout=timeout))
        if not replies:
            return False, {"ok": False, "error": f"no reply from vehicle '{self.vehicle_id}' within {timeout:g} s"}
        r = replies[0]
        if r.ok is not None:
            return True, json.loads(r.ok.payload.to_string())
        text = r.err.payload.to_string()
        try:
            return False, json.loads(text)
        except ValueError:
            return False, {"ok": False, "error": text}

    def subscribe(self, callback: Callable[[str, dict], None], topics=("**",)) -> None:
        """``callback(topic, message)`` for telemetry on ``liva/<id>/tm/<topic>``."""
        prefix = key(self.vehicle_id, "tm") + "/"

        def cb(sample):
            try:
                callback(str(sample.key_expr)[len(prefix):], json.loads(sample.payload.to_string()))
            except Exception:
                pass
        for t in topics:
            self._subs.append(self.session.declare_subscriber(prefix + t, cb))

    def on_presence(self, callback: Callable[[bool], None]) -> None:
        """``callback(True)`` when the vehicle's liveliness token appears, ``False`` when it goes."""
        import zenoh

        def cb(sample):
            try:
                callback(sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                pass
        self._subs.append(self.session.liveliness().declare_subscriber(key(self.vehicle_id, "alive"), cb,
                                                                       history=True))

    def alive(self, timeout: float = 2.0) -> bool:
        replies = list(self.session.liveliness().get(key(self.vehicle_id, "alive"), timeout=timeout))
        return any(r.ok is not None for r in replies)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self.session.close()
