"""Operator commands: checked off the loop, applied on it, in order, one small request at a time.

Two halves:

* :class:`CommandIntake` -- any thread (zenoh's).  A command's payload is refused *unread* when
  it is larger than ``telemetry.commands.max_bytes`` or when its rate limit (a token bucket:
  ``rate_hz``/``burst`` for the actuating commands, ``status_rate_hz`` for ``status``) is spent;
  otherwise it is parsed and validated by :func:`validate` (types, ranges, known fields: all that
  needs no daemon state) into a small :class:`Request`, queued (``queue`` deep; full: refused),
  and answered through a :class:`concurrent.futures.Future`.  Nothing there ever blocks or waits
  for the loop.  Requests from one client carry a sequence number; one that arrives after a later
  one of the same client is refused, so a client's commands are applied in the order it sent
  them.
* :func:`apply` -- the daemon's loop, between ticks: takes a few queued requests (FIFO), checks what
  depends on the state (mode, health, the flying gains, the pool) and changes the daemon.  It is
  cheap by construction: every request is already a validated, bounded object.

A refused command raises :class:`CommandError` (or the state machine's ``TransitionError``)
saying why; nothing changed.  A refused *value* is never echoed: messages show it through
:func:`~liva_fsw.core.config.summarise` (short values as they are, long ones as type, size and a
few characters), so a 50 MB payload costs a counter, not a 50 MB reply, log line and event.

Commands: ``status``, ``arm``, ``disarm``, ``start`` (trajectory, duration_s, waypoints,
max_speed_m_s), ``abort`` (action: neutral | surface | hold), ``set_gains`` (one axis, or several).
"""
from __future__ import annotations

import collections
import copy
import json
import math
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from liva_fsw.app.daemon.state import Mode, TransitionError
from liva_fsw.core.config import summarise
from liva_fsw.core.constants import DOF_NAMES, TRAJECTORIES

if TYPE_CHECKING:
    from liva_fsw.app.daemon.loop import Daemon

ABORT_ACTIONS = ("neutral", "surface", "hold")
BUILT = "_built"          # a start request's reference, built off the loop by the intake's prepare hook
COMMANDS = ("arm", "disarm", "start", "abort", "set_gains", "status")
START_FIELDS = {"trajectory", "duration_s", "waypoints", "max_speed_m_s"}


class CommandError(ValueError):
    """A refused command; the message says why.  Nothing changed."""


def _show(v: Any) -> str:
    return repr(summarise(v))


def _only_keys(req: dict, allowed: set[str], cmd: str) -> None:
    extra = [k for k in req if k not in allowed]
    if extra:
        shown = ", ".join(_show(k) for k in sorted(extra)[:5]) + (f" and {len(extra) - 5} more" if len(extra) > 5 else "")
        raise CommandError(f"{cmd}: unknown field(s) [{shown}]; allowed: {sorted(allowed) or 'none'}")


def _number(req: dict, key: str, cmd: str, lo: float, hi: float) -> float:
    v = req[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CommandError(f"{cmd}: {key} must be a finite number, got {_show(v)}")
    if not lo <= v <= hi:
        raise CommandError(f"{cmd}: {key} = {_show(v)} outside [{lo:g}, {hi:g}]")
    return float(v)


def parse_request(payload: bytes | None) -> dict:
    """A command's JSON object (empty payload = {}); ValueError saying why when it is not one."""
    if not payload:
        return {}
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError("request payload is not UTF-8 text") from None
    if not text.strip():
        return {}
    try:
        obj = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(f"{c} is not allowed")))
    except json.JSONDecodeError as exc:
        raise ValueError(f"malformed JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except RecursionError:
        raise ValueError("malformed JSON: nested too deeply") from None
    if not isinstance(obj, dict):
        raise ValueError(f"request must be a JSON object, got {type(obj).__name__}")
    return obj


# ---- validation without the daemon (any thread) ----------------------------------------------------

def _v_empty(name: str):
    def v(req: dict) -> dict:
        _only_keys(req, set(), name)
        return {}
    return v


def _v_start(req: dict) -> dict:
    from liva_fsw.core.waypoints import WaypointError, parse_waypoints
    _only_keys(req, START_FIELDS, "start")
    out: dict = {}
    if "trajectory" in req:
        kind = req["trajectory"]
        if kind not in TRAJECTORIES:
            raise CommandError(f"start: trajectory = {_show(kind)}: one of {', '.join(TRAJECTORIES)}")
        out["trajectory"] = kind
    if "duration_s" in req:
        out["duration_s"] = _number(req, "duration_s", "start", 0.1, 86400.0)
    if "max_speed_m_s" in req:
        out["max_speed_m_s"] = _number(req, "max_speed_m_s", "start", 0.01, 3.0)
    if "waypoints" in req:
        try:
            out["waypoints"] = parse_waypoints(req["waypoints"])
        except WaypointError as exc:
            raise CommandError(f"start: waypoints{exc.where} = {_show(exc.value)}: {exc.allowed}") from None
    return out


def _v_abort(req: dict) -> dict:
    _only_keys(req, {"action"}, "abort")
    action = req.get("action", "hold")
    if action not in ABORT_ACTIONS:
        raise CommandError(f"abort: action = {_show(action)}: one of {', '.join(ABORT_ACTIONS)}")
    return {"action": action}


def _v_set_gains(req: dict) -> dict:
    from liva_fsw.core.controllers import GAIN_KEYS, GAIN_LIMITS
    if "axis" in req:
        _only_keys(req, {"axis", "gains"}, "set_gains")
        if not isinstance(req["axis"], str):
            raise CommandError(f"set_gains: axis must be a string, got {_show(req['axis'])}")
        if not isinstance(req.get("gains"), dict):
            raise CommandError("set_gains: gains must be an object like {\"K_P\": 1.0}")
        changes = {req["axis"]: req["gains"]}
    else:
        _only_keys(req, {"gains"}, "set_gains")
        changes = req.get("gains")
        if not isinstance(changes, dict) or not changes:
            raise CommandError("set_gains: give {\"axis\": \"x\", \"gains\": {...}} or {\"gains\": {\"x\": {...}, ...}}")
    out: dict[str, dict[str, float]] = {}
    for axis, vals in changes.items():
        if axis not in DOF_NAMES:
            raise CommandError(f"set_gains: unknown axis {_show(axis)}; one of {', '.join(DOF_NAMES)}")
        if not isinstance(vals, dict) or not vals:
            raise CommandError(f"set_gains: gains for {axis} must be a non-empty object of {', '.join(GAIN_KEYS)}")
        out[axis] = {}
        for k, v in vals.items():
            if k not in GAIN_LIMITS:
                raise CommandError(f"set_gains: unknown gain {_show(k)}; one of {', '.join(GAIN_KEYS)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise CommandError(f"set_gains: gain {axis}.{k} must be a finite number, got {_show(v)}")
            lo, hi = GAIN_LIMITS[k]
            if not lo <= v <= hi:
                raise CommandError(f"set_gains: gain {axis}.{k} = {_show(v)} outside [{lo:g}, {hi:g}]")
            out[axis][k] = float(v)
    return {"gains": out}


VALIDATORS = {"status": _v_empty("status"), "arm": _v_empty("arm"), "disarm": _v_empty("disarm"),
              "start": _v_start, "abort": _v_abort, "set_gains": _v_set_gains}


def validate(name: str, req: dict) -> dict:
    """The request of command ``name`` checked for everything that needs no daemon state; returns
    the cleaned request (numbers as floats, waypoints parsed).  CommandError saying why."""
    v = VALIDATORS.get(name)
    if v is None:
        raise CommandError(f"unknown command {_show(name)}; one of {', '.join(COMMANDS)}")
    if not isinstance(req, dict):
        raise CommandError(f"{name}: request must be a JSON object, got {type(req).__name__}")
    return v(req)


# ---- the loop side: state-dependent checks and the change itself ---------------------------------

def _status(d: Daemon, now: float, req: dict) -> dict:
    return d.status(now)


def _arm(d: Daemon, now: float, req: dict) -> dict:
    healthy, why = d.health(now)
    d._transition("arm", "operator arm", healthy=healthy, health_reason=why)
    d._soft_reset()
    d.hold_ref = d._hold_here()
    return {"mode": d.sm.mode.value}


def _disarm(d: Daemon, now: float, req: dict) -> dict:
    d._transition("disarm", "operator disarm")
    d._to_neutral_now()
    d.action = None
    d.ref_obj = None
    d.t_mission0 = None
    return {"mode": d.sm.mode.value}


def _start(d: Daemon, now: float, req: dict) -> dict:
    d.sm.check("start")     # wrong state first: says so before anything else
    built = req.get(BUILT)
    kind, ref, duration = built if built is not None else d.build_mission(req)
    healthy, why = d.health(now)
    d._start_mission(now, kind, ref, duration, healthy, why)
    return {"mode": d.sm.mode.value, "trajectory": kind, "duration_s": duration}


def _abort(d: Daemon, now: float, req: dict) -> dict:
    d.sm.check("abort")
    d._enter_abort(now, req["action"], "operator abort")
    return {"mode": d.sm.mode.value, "action": d.action}


def gain_change_refusal(axis: str, key: str, value: float, flying: float, ratio: float) -> str | None:
    """Why ``value`` is too far from the flying set's ``flying`` (None: it is not).  A gain may move
    within a factor ``ratio`` of the flying value, keeping its sign; a gain that flies at (about)
    zero may move by :data:`GAIN_ZERO_BAND` (K_I = 0 -> 0.1 is a small step; 0 -> 10 is not)."""
    band = GAIN_ZERO_BAND.get(key, 0.0)
    if abs(value - flying) <= band:
        return None
    if flying != 0.0 and value * flying > 0.0:
        r = value / flying
        if 1.0 / ratio <= r <= ratio:
            return None
    lo, hi = sorted((flying / ratio, flying * ratio)) if flying != 0.0 else (0.0, 0.0)
    return (f"set_gains: gain {axis}.{key} = {_show(value)} is too far from the flying {flying:.6g} "
            f"(allowed: within a factor {ratio:g}, [{min(lo, flying - band):.6g}, {max(hi, flying + band):.6g}]; "
            f"daemon.gain_change_ratio)")


# |change| always allowed, whatever the flying value (mostly for gains flying at zero)
GAIN_ZERO_BAND = {"K_P": 0.05, "K_I": 0.05, "K_D": 0.05, "alpha": 0.05, "beta": 0.05, "a": 0.0}


def set_gains(d: Daemon, now: float, req: dict) -> dict:
    """``{"gains": {"x": {...}, ...}}`` (validated): every change is checked against the flying
    set (the gains the daemon was started with), in the states that allow it; only if all pass do
    they reach the pipeline."""
    mode = d.sm.mode
    if mode not in (Mode.IDLE, Mode.ARMED, Mode.MISSION):
        raise TransitionError(f"set_gains is not allowed in state '{mode.value}' (idle, armed, mission)")
    if mode == Mode.MISSION and not d.cfg.gains_in_mission:
        raise TransitionError("set_gains is refused while a mission flies (daemon.gains_in_mission = false); "
                              "change gains when armed or idle")
    changes = req["gains"]
    ratio = d.cfg.gain_change_ratio
    for axis, vals in changes.items():
        for k, v in vals.items():
            why = gain_change_refusal(axis, k, v, d.flying_gains.get(axis, k), ratio)
            if why:
                raise CommandError(why)
    trial = copy.deepcopy(d.gains)
    for axis, vals in changes.items():
        trial.set(axis, **vals)        # ValueError says what is wrong; trial only
    for axis, vals in changes.items():
        d.pipe.set_gains(axis, **vals)
    return {"gains": {ax: d.gains.as_dict()[ax] for ax in changes}}


HANDLERS = {"status": _status, "arm": _arm, "disarm": _disarm, "start": _start, "abort": _abort,
            "set_gains": set_gains}


def apply(d: Daemon, now: float, name: str, req: dict) -> dict:
    """Run one validated command on the daemon at time ``now`` (the loop); returns its reply."""
    return HANDLERS[name](d, now, req)


def handle(d: Daemon, now: float, name: str, req: dict) -> dict:
    """Validate and run one command on the daemon at time ``now``; returns its reply."""
    return apply(d, now, name, validate(name, req))


# ---- the intake: zenoh's threads -> the loop ---------------------------------------------------------

@dataclass
class Request:
    """One validated command waiting for the loop."""
    name: str
    req: dict
    client: str
    seq: int | None
    future: Future
    t: float


@dataclass
class _Bucket:
    rate: float
    burst: float
    tokens: float = -1.0
    t: float = 0.0

    def take(self, now: float) -> bool:
        if self.tokens < 0:
            self.tokens, self.t = self.burst, now
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class IntakeStats:
    received: int = 0
    queued: int = 0
    applied: int = 0
    refused: dict = field(default_factory=lambda: collections.Counter())   # reason kind -> count
    last_refusal: str = ""


class CommandIntake:
    """Thread-safe hand-off of commands from zenoh's threads to the daemon's loop (see the module
    docstring).  ``submit`` never blocks and never raises; ``take`` (the loop) pops up to n
    queued requests, oldest first."""

    MAX_CLIENTS = 256

    def __init__(self, limits, *, clock=time.monotonic, prepare=None):
        self.limits = limits
        self.clock = clock
        # prepare(name, request) -> request, on the submitting thread: the expensive part of a
        # command (a start's reference: a 1000-waypoint route takes 20-30 ms to build) done off the loop
        self.prepare = prepare
        self._lock = threading.Lock()
        self._queue: collections.deque[Request] = collections.deque()
        self._cmd_bucket = _Bucket(float(limits.rate_hz), float(limits.burst))
        self._status_bucket = _Bucket(float(limits.status_rate_hz), max(float(limits.status_rate_hz), 1.0))
        self._last_seq: collections.OrderedDict[str, int] = collections.OrderedDict()
        self.stats = IntakeStats()
        self._reported: collections.Counter = collections.Counter()

    def _refuse(self, kind: str, message: str) -> Future:
        self.stats.refused[kind] += 1
        self.stats.last_refusal = message
        f: Future = Future()
        f.set_exception(CommandError(message))
        return f

    def submit(self, name: str, payload, *, size: int | None = None, client: str = "",
               seq: int | None = None) -> Future:
        """Offer one command.  ``payload``: bytes, or a callable returning them (read only once
        the size and the rate limit allow it); ``size``: its length in bytes when known before
        reading it.  Returns a Future of the reply dict (its exception: why it was refused)."""
        try:
            return self._submit(name, payload, size, str(client)[:64], seq)
        except Exception as exc:                 # never raise into zenoh's thread
            return self._refuse("error", f"{name}: refused: {type(exc).__name__}: {summarise(str(exc))}")

    def _submit(self, name, payload, size, client, seq) -> Future:
        now = self.clock()
        with self._lock:
            self.stats.received += 1
            if name not in VALIDATORS:
                return self._refuse("unknown", f"unknown command {_show(name)}; one of {', '.join(COMMANDS)}")
            limit = self.limits.max_bytes
            if size is not None and size > limit:
                return self._refuse("too_large", f"{name}: payload of {size} bytes is larger than the limit of "
                                                 f"{limit} bytes (telemetry.commands.max_bytes); not read")
            bucket = self._status_bucket if name == "status" else self._cmd_bucket
            if not bucket.take(now):
                rate = self.limits.status_rate_hz if name == "status" else self.limits.rate_hz
                return self._refuse("rate", f"{name}: rate limit: more than {rate:g} commands/s "
                                            f"(telemetry.commands); try again later")
        data = payload() if callable(payload) else payload
        if data is not None and len(data) > self.limits.max_bytes:
            with self._lock:
                return self._refuse("too_large", f"{name}: payload of {len(data)} bytes is larger than the limit "
                                                 f"of {self.limits.max_bytes} bytes (telemetry.commands.max_bytes)")
        try:
            req = validate(name, parse_request(data))
            if self.prepare is not None:
                req = self.prepare(name, req)
        except (CommandError, ValueError) as exc:
            with self._lock:
                return self._refuse("invalid", str(exc) if isinstance(exc, CommandError) else f"{name}: {exc}")
        fut: Future = Future()
        with self._lock:
            if seq is not None and client:
                last = self._last_seq.get(client)
                if last is not None and seq <= last:
                    return self._refuse("order", f"{name}: out of order: sequence {seq} from client {client} "
                                                 f"arrived after {last}; not applied")
                self._last_seq[client] = seq
                self._last_seq.move_to_end(client)
                while len(self._last_seq) > self.MAX_CLIENTS:
                    self._last_seq.popitem(last=False)
            if len(self._queue) >= self.limits.queue:
                return self._refuse("busy", f"{name}: the daemon has {len(self._queue)} commands waiting "
                                            f"(telemetry.commands.queue); try again later")
            self._queue.append(Request(name, req, client, seq, fut, now))
            self.stats.queued += 1
        return fut

    def pending(self) -> int:
        return len(self._queue)

    def take(self, n: int) -> list[Request]:
        """Up to ``n`` queued requests, oldest first (the loop)."""
        if not self._queue:
            return []
        out = []
        with self._lock:
            while self._queue and len(out) < n:
                out.append(self._queue.popleft())
        return out

    def new_refusals(self) -> tuple[dict, str]:
        """Refusals counted since the last call, by kind, and the last message (for one note)."""
        with self._lock:
            now = collections.Counter(self.stats.refused)
            new = now - self._reported
            self._reported = now
            return dict(new), self.stats.last_refusal

    def drain(self, reason: str) -> None:
        """Refuse everything still queued (the daemon is stopping)."""
        for r in self.take(1 << 30):
            if not r.future.done():
                r.future.set_exception(CommandError(f"{r.name}: not applied: {reason}"))


def reply_of(fut: Future, timeout: float) -> tuple[bool, dict]:
    """(ok, reply) of a submitted command, waiting at most ``timeout`` s (zenoh's reply thread)."""
    try:
        return True, fut.result(timeout=max(0.0, timeout))
    except TimeoutError:
        return False, {"error": "the daemon did not answer in time (its loop is busy or stopping)"}
    except Exception as exc:
        return False, {"error": str(exc) or type(exc).__name__}


def jsonable_request(req: dict) -> dict:
    """A validated request as plain JSON types (waypoints back to rows) for logs."""
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in req.items()}
