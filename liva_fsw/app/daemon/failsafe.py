"""Failsafes, ArduSub style: one small function per hazard, all of the same shape.

Each hazard is a pure function ``check_xxx(snap, cfg) -> str | None`` that looks at one
:class:`Snapshot` of the daemon (taken once per control tick) and returns None when healthy or a
one-line reason when the hazard is present.  :class:`Failsafe` wraps one of them with the common
logic of ArduSub's ``failsafe_*`` functions:

* disabled -> do nothing;
* healthy -> clear, and note "resolved" once if it had fired;
* hazard present -> held for ``window_s`` -> act once (the configured action) and log the event;
  warnings while it is held are rate-limited.

Actions, from least to most drastic:

* ``warn``    -- log and publish only;
* ``hold``    -- hold position and attitude with the sensors that are left (an axis whose sensor
  is gone gets no feedback); needs the IMU, else it becomes ``neutral``;
* ``surface`` -- controlled ascent: level attitude, hold x/y, reference rising to the surface;
  needs IMU and position, else it becomes ``neutral``;
* ``neutral`` -- every thruster at neutral PWM.  The LIVA is positively buoyant (B = 128.7 N >
  W = 126.55 N) so a neutral vehicle rises to the surface by itself.

When several failsafes are active the most drastic action wins, and an action never softens by
itself: only ``disarm`` (an operator's acknowledgement) clears an abort.  A hold that fails
(``hold_error``: the vehicle drifts from the held point, armed or in abort ``hold``) escalates to
``surface``.  A stalled control loop (``loop_stall``: a tick far later than its period) is a fault
like a stale sensor: its action, and the daemon re-initialises the estimator and observer from the
newest samples.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

ACTIONS = ("warn", "hold", "surface", "neutral")
SEVERITY = {a: i for i, a in enumerate(ACTIONS)}


@dataclass(frozen=True)
class Snapshot:
    """What the failsafes look at, once per tick (all SI, NED)."""

    t: float
    mode: str                       # state machine mode (boot/idle/armed/mission/abort)
    imu_age_s: float                # now - stamp of the newest IMU sample (inf: never)
    pos_age_s: float                # now - stamp of the newest position fix (inf: never)
    link_ok: bool                   # thruster output link up and output confirmed
    link_detail: str = ""
    finite_ok: bool = True          # every input/intermediate of the tick was finite
    finite_detail: str = ""
    pos_error_m: float = 0.0        # |eta[:3] - r[:3]|
    att_error_rad: float = 0.0      # max |eta[3:] - r[3:]|
    depth_m: float = 0.0            # z (NED, down positive)
    mission_elapsed_s: float = 0.0  # time since start (0 when not in a mission)
    mission_limit_s: float = math.inf  # mission timeout (reference duration + margin)
    loop_gap_s: float = 0.0         # time since the previous tick (a stall: far beyond the period)
    holding: bool = False           # holding a point: armed, or abort "hold"


class TickSnapshot:
    """The daemon's :class:`Snapshot`, one object filled in place at every tick (the frozen
    dataclass costs a few microseconds to build, at 1 kHz); the same fields, the same meaning.
    The failsafes only read it during :meth:`FailsafeMonitor.update`, and keep nothing of it."""

    __slots__ = tuple(Snapshot.__dataclass_fields__)

    def __init__(self, **kw):
        for name, f in Snapshot.__dataclass_fields__.items():
            setattr(self, name, kw.get(name, f.default))


@dataclass(frozen=True)
class FailsafeConfig:
    name: str
    enabled: bool = True
    threshold: float = 0.0
    window_s: float = 0.0
    action: str = "neutral"
    threshold2: float = math.inf     # second bound where a hazard has two (attitude error)


# ---- one function per hazard --------------------------------------------------------------

def check_stale_imu(s: Snapshot, c: FailsafeConfig) -> str | None:
    if s.imu_age_s > c.threshold:
        age = "never received" if math.isinf(s.imu_age_s) else f"{s.imu_age_s * 1e3:.0f} ms old"
        return f"IMU sample {age} (limit {c.threshold * 1e3:.0f} ms)"
    return None


def check_stale_position(s: Snapshot, c: FailsafeConfig) -> str | None:
    if s.pos_age_s > c.threshold:
        age = "never received" if math.isinf(s.pos_age_s) else f"{s.pos_age_s * 1e3:.0f} ms old"
        return f"position fix {age} (limit {c.threshold * 1e3:.0f} ms)"
    return None


def check_thruster_link(s: Snapshot, c: FailsafeConfig) -> str | None:
    if not s.link_ok:
        return f"thruster output link lost{': ' + s.link_detail if s.link_detail else ''}"
    return None


def check_non_finite(s: Snapshot, c: FailsafeConfig) -> str | None:
    if not s.finite_ok:
        return f"non-finite number in the pipeline{': ' + s.finite_detail if s.finite_detail else ''}"
    return None


def check_tracking_error(s: Snapshot, c: FailsafeConfig) -> str | None:
    if s.mode != "mission":
        return None
    if s.pos_error_m > c.threshold:
        return f"position tracking error {s.pos_error_m:.2f} m > {c.threshold:.2f} m"
    if s.att_error_rad > c.threshold2:
        return (f"attitude tracking error {math.degrees(s.att_error_rad):.1f} deg > "
                f"{math.degrees(c.threshold2):.1f} deg")
    return None


def check_depth_limit(s: Snapshot, c: FailsafeConfig) -> str | None:
    if s.depth_m > c.threshold:
        return f"depth {s.depth_m:.2f} m beyond limit {c.threshold:.2f} m"
    return None


def check_loop_stall(s: Snapshot, c: FailsafeConfig) -> str | None:
    if s.loop_gap_s > c.threshold:
        return f"control loop stalled {s.loop_gap_s * 1e3:.0f} ms (limit {c.threshold * 1e3:.0f} ms)"
    return None


def check_hold_error(s: Snapshot, c: FailsafeConfig) -> str | None:
    """A hold that does not hold: the vehicle drifts from the held point (the escalation of a
    hold, ArduSub style: its action, surface, is stronger than hold)."""
    if not s.holding:
        return None
    if s.pos_error_m > c.threshold:
        return f"hold failing: {s.pos_error_m:.2f} m from the held point > {c.threshold:.2f} m"
    if s.att_error_rad > c.threshold2:
        return (f"hold failing: attitude {math.degrees(s.att_error_rad):.1f} deg from the held one > "
                f"{math.degrees(c.threshold2):.1f} deg")
    return None


def check_mission_timeout(s: Snapshot, c: FailsafeConfig) -> str | None:
    if s.mode == "mission" and s.mission_elapsed_s > s.mission_limit_s:
        return f"mission running {s.mission_elapsed_s:.1f} s > limit {s.mission_limit_s:.1f} s"
    return None


HAZARDS: dict[str, Callable[[Snapshot, FailsafeConfig], str | None]] = {
    "stale_imu": check_stale_imu,
    "stale_position": check_stale_position,
    "thruster_link": check_thruster_link,
    "non_finite": check_non_finite,
    "tracking_error": check_tracking_error,
    "depth_limit": check_depth_limit,
    "mission_timeout": check_mission_timeout,
    "loop_stall": check_loop_stall,
    "hold_error": check_hold_error,
}

# Hazards that only matter while the thrusters are live (armed/mission/abort).  The sensor and
# link checks also run when idle so that telemetry shows health, but they act only when live.
ACTIVE_MODES = ("armed", "mission", "abort")


@dataclass
class Event:
    t: float
    name: str
    kind: str          # "triggered" | "warning" | "resolved"
    action: str
    reason: str

    def as_dict(self) -> dict:
        return {"t": self.t, "name": self.name, "kind": self.kind, "action": self.action,
                "reason": self.reason}


@dataclass
class Failsafe:
    """One hazard with its configuration and the common disabled/clear/hold/act/log logic."""

    cfg: FailsafeConfig
    check: Callable[[Snapshot, FailsafeConfig], str | None]
    warn_interval_s: float = 1.0
    bad_since: float | None = None
    active: bool = False           # fired and not yet resolved
    reason: str = ""
    last_warn: float = -math.inf
    count: int = 0

    def update(self, s: Snapshot) -> Event | None:
        c = self.cfg
        if not c.enabled:
            return None
        return self.seen(s, self.check(s, c))

    def seen(self, s: Snapshot, why: str | None) -> Event | None:
        """The common logic on the check's verdict ``why`` (None: healthy) for snapshot ``s``."""
        c = self.cfg
        if why is None:
            self.bad_since = None
            self.reason = ""
            if self.active:
                self.active = False
                return Event(s.t, c.name, "resolved", c.action, "condition cleared")
            return None
        self.reason = why
        if self.bad_since is None:
            self.bad_since = s.t
        if s.mode not in ACTIVE_MODES:
            return None           # not live: health shows it, nothing to act on
        if not self.active and s.t - self.bad_since >= c.window_s:
            self.active = True
            self.count += 1
            self.last_warn = s.t
            return Event(s.t, c.name, "triggered", c.action, why)
        if self.active and s.t - self.last_warn >= self.warn_interval_s:
            self.last_warn = s.t
            return Event(s.t, c.name, "warning", c.action, why)
        return None


@dataclass
class FailsafeMonitor:
    failsafes: list[Failsafe] = field(default_factory=list)

    @classmethod
    def from_configs(cls, configs: dict[str, FailsafeConfig]) -> "FailsafeMonitor":
        unknown = set(configs) - set(HAZARDS)
        if unknown:
            raise KeyError(f"unknown failsafe(s) {sorted(unknown)}; known: {sorted(HAZARDS)}")
        return cls([Failsafe(configs[n], HAZARDS[n]) for n in HAZARDS if n in configs])

    def update(self, s: Snapshot) -> list[Event]:
        """Every enabled failsafe on ``s`` (the same logic as :meth:`Failsafe.update`, with the
        healthy-and-quiet case, nearly every tick, short-cut: nothing to clear, nothing to say)."""
        out = []
        for fs in self.failsafes:
            c = fs.cfg
            if not c.enabled:
                continue
            why = fs.check(s, c)
            if why is None and fs.bad_since is None and not fs.active:
                if fs.reason:
                    fs.reason = ""
                continue
            ev = fs.seen(s, why)
            if ev is not None:
                out.append(ev)
        return out

    def health(self) -> dict[str, str]:
        """name -> "" (healthy) or the current reason; disabled ones are left out."""
        return {fs.cfg.name: fs.reason for fs in self.failsafes if fs.cfg.enabled}

    def active(self) -> list[Failsafe]:
        return [fs for fs in self.failsafes if fs.active]


def stronger(a: str | None, b: str | None) -> str | None:
    """The more drastic of two actions (None = no action)."""
    if a is None:
        return b
    if b is None:
        return a
    return a if SEVERITY[a] >= SEVERITY[b] else b
