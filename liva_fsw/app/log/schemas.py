"""The flight log's own message types: compact, fixed-layout CDR messages with ``ros2msg`` schemas.

Foxglove's well-known schemas (protobuf, written by foxglove-sdk) carry what they fit: the 3-D
scene, transforms, the camera image and its annotations, log messages.  The numbers of the control
loop have no well-known schema, so they get these: every field is a fixed-size number or array
(no strings, no sequences), so a message is one fixed little-endian layout (OMG CDR, the encoding
ROS 2 uses; schema encoding ``ros2msg``, message encoding ``cdr``, both MCAP well-known encodings
that Foxglove, ``mcap-ros2-support`` and the MCAP CLI decode without any file of ours).  The same
layout is a numpy structured dtype, so the writer packs a message with one ``tobytes()`` and the
reader decodes a whole channel with one ``np.frombuffer``.

Fields are declared once (:class:`CdrType`) and both the schema text and the dtype come from that
list.  Fields are ordered by decreasing alignment (float64, then 4-byte, 2-byte, 1-byte types), so
the CDR layout has no padding and equals the packed dtype.  Float fields are float32 except times
(float64); a value that is unknown is NaN.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ENCAPSULATION = b"\x00\x01\x00\x00"        # CDR, little endian, no options (XCDR1 "CDR_LE")
MESSAGE_ENCODING = "cdr"
SCHEMA_ENCODING = "ros2msg"

_TYPES = {"float64": "<f8", "float32": "<f4", "uint32": "<u4", "int32": "<i4", "uint16": "<u2",
          "uint8": "u1", "int8": "i1"}

# Modes and failsafe actions as numbers (the constants of the schemas below).
MODES = ("boot", "idle", "armed", "mission", "abort")
ACTIONS = ("", "warn", "hold", "surface", "neutral")
MODE_CODE = {m: i for i, m in enumerate(MODES)}
ACTION_CODE = {a: i for i, a in enumerate(ACTIONS)}


@dataclass(frozen=True)
class CdrType:
    """A fixed-layout message type: ``name`` (``package/msg/Name``), a description, its fields
    ``(name, type, count, comment)`` (count 0 = a scalar) and constants ``(type, NAME, value)``."""

    name: str
    doc: str
    fields: tuple
    constants: tuple = ()
    dtype: np.dtype = field(init=False, compare=False)

    def __post_init__(self):
        last = 8
        parts = []
        for fname, ftype, count, _ in self.fields:
            size = np.dtype(_TYPES[ftype]).itemsize
            if size > last:
                raise ValueError(f"{self.name}.{fname}: fields must come in decreasing alignment (CDR padding)")
            last = size
            parts.append((fname, _TYPES[ftype], (count,)) if count else (fname, _TYPES[ftype]))
        object.__setattr__(self, "dtype", np.dtype(parts))

    @property
    def schema_text(self) -> str:
        lines = [f"# {ln}" if ln else "#" for ln in self.doc.strip().splitlines()]
        for ctype, cname, value in self.constants:
            lines.append(f"{ctype} {cname}={value}")
        for fname, ftype, count, comment in self.fields:
            t = f"{ftype}[{count}]" if count else ftype
            lines.append(f"{t} {fname}" + (f"  # {comment}" if comment else ""))
        return "\n".join(lines) + "\n"

    @property
    def size(self) -> int:
        return len(ENCAPSULATION) + self.dtype.itemsize

    def empty(self, n: int = 1) -> np.ndarray:
        """``n`` records, floats NaN and integers 0 (fill what is known, encode)."""
        a = np.zeros(n, self.dtype)
        for fname, ftype, _, _ in self.fields:
            if ftype.startswith("float"):
                a[fname] = np.nan
        return a

    def encode(self, rec: np.ndarray) -> bytes:
        """One record (a 0-d or length-1 structured array of :attr:`dtype`) -> the CDR message."""
        return ENCAPSULATION + rec.tobytes()

    def decode(self, payloads) -> np.ndarray:
        """Messages (bytes) -> a structured array (one row each); raises ValueError on a payload
        that is not this type's layout."""
        n = len(payloads)
        if n == 0:
            return np.zeros(0, self.dtype)
        size = self.size
        bad = [i for i, p in enumerate(payloads) if len(p) != size or p[:2] != ENCAPSULATION[:2]]
        if bad:
            p = payloads[bad[0]]
            raise ValueError(f"{self.name}: message {bad[0]} is {len(p)} bytes (header {p[:4].hex()}), "
                             f"expected {size} bytes of CDR little-endian")
        raw = b"".join(p[4:] for p in payloads)
        return np.frombuffer(raw, self.dtype).copy()


def parse_schema(name: str, text: str) -> CdrType:
    """A fixed-layout type from its ``ros2msg`` text (as written in a log's schema record), so a
    log is decoded by its own layout: fields added by a later version, or missing, are named.
    ValueError for anything outside the fixed-layout subset (sequences, strings, nested types)."""
    fields, consts = [], []
    for ln in text.splitlines():
        body = ln.split("#", 1)[0].strip()
        if not body:
            continue
        comment = ln.split("#", 1)[1].strip() if "#" in ln else ""
        typ, _, rest = body.partition(" ")
        rest = rest.strip()
        if "=" in rest:
            cname, _, value = rest.partition("=")
            consts.append((typ, cname.strip(), value.strip()))
            continue
        count = 0
        if typ.endswith("]"):
            typ, _, n = typ[:-1].partition("[")
            if not n.isdigit():
                raise ValueError(f"{name}: {body!r}: only fixed-size arrays are part of the layout")
            count = int(n)
        if typ not in _TYPES:
            raise ValueError(f"{name}: {body!r}: type {typ!r} is not a fixed-size number")
        fields.append((rest, typ, count, comment))
    return CdrType(name, "", tuple(fields), tuple(consts))


_MODE_CONSTS = tuple(("uint8", f"MODE_{m.upper()}", i) for i, m in enumerate(MODES))
_ACTION_CONSTS = tuple(("uint8", f"ACTION_{(a or 'none').upper()}", i) for i, a in enumerate(ACTIONS))

CONTROL = CdrType(
    "liva_msgs/msg/ControlTick",
    """One control tick of the LIVA flight daemon, at the control rate (1 kHz): what the model-free
controller estimated and what went to the thrusters.  The message's log time is the tick's time on
the daemon clock.  Axes x y z phi theta psi (NED pool frame, SI units); thrusters T1..T6.""",
    (
        ("f_hat", "float32", 6, "F_hat, the model-free estimate of the unknown dynamics (eq. 26)"),
        ("thrust_n", "float32", 6, "allocated thrust per thruster [N] (u_i = thrust_n / K_T)"),
        ("compute_us", "uint32", 0, "time the tick took on the loop thread [us]"),
        ("late_us", "uint32", 0, "how late the tick started after its deadline [us]"),
        ("pwm_us", "uint16", 6, "PWM the daemon commanded per thruster [us, rounded]"),
        ("mode", "uint8", 0, "MODE_*"),
        ("action", "uint8", 0, "ACTION_* (failsafe action in force)"),
        ("saturated", "uint8", 0, "bit i set: thruster i+1 saturated"),
        ("ok", "uint8", 0, "1: estimate and command valid"),
    ),
    _MODE_CONSTS + _ACTION_CONSTS,
)

STATE = CdrType(
    "liva_msgs/msg/VehicleState",
    """The vehicle's state, reference and tracking errors at the state rate (100 Hz by default;
decimated from the control ticks: the vehicle's motion is below 5 Hz).  eta = [x y z phi theta psi]
in the NED pool frame [m, rad]; NaN where a value is not known (eta_true and e_real exist only on
a simulated backend).""",
    (
        ("t_mission", "float64", 0, "time since mission start [s] (-1: no mission)"),
        ("eta_meas", "float32", 6, "newest measured eta (camera position, IMU attitude)"),
        ("eta_hat", "float32", 6, "estimated eta"),
        ("eta_dot_hat", "float32", 6, "estimated d(eta)/dt"),
        ("r", "float32", 6, "reference"),
        ("r_dot", "float32", 6, "reference rate"),
        ("e", "float32", 6, "tracking error the controller sees, eta_hat - r (angles wrapped)"),
        ("e_real", "float32", 6, "true tracking error eta_true - r (simulated backend)"),
        ("eta_true", "float32", 6, "true eta (simulated backend)"),
        ("u", "float32", 6, "controller output per axis (eq. 25-33)"),
        ("tau_c", "float32", 6, "commanded generalised force [N, N m]"),
        ("pwm_out_us", "float32", 6, "PWM the board reports it outputs (NaN: no report)"),
        ("imu_age_s", "float32", 0, "age of the newest IMU sample"),
        ("pos_age_s", "float32", 0, "age of the newest position fix"),
        ("mode", "uint8", 0, "MODE_*"),
        ("action", "uint8", 0, "ACTION_*"),
        ("ok", "uint8", 0, "1: estimate valid"),
        ("log_ok", "uint8", 0, "1: the flight log is being written"),
    ),
    _MODE_CONSTS + _ACTION_CONSTS,
)

TIMING = CdrType(
    "liva_msgs/msg/LoopTiming",
    """Control-loop timing over the last window (1 s): how many ticks ran, how many deadlines were
skipped, compute time and lateness of the ticks, and the flight log's own health.""",
    (
        ("window_s", "float64", 0, "length of the window [s]"),
        ("rate_hz", "float32", 0, "ticks that ran per second in the window"),
        ("compute_median_us", "float32", 0, ""),
        ("compute_p99_us", "float32", 0, ""),
        ("compute_max_us", "float32", 0, ""),
        ("late_median_us", "float32", 0, ""),
        ("late_p99_us", "float32", 0, ""),
        ("late_max_us", "float32", 0, ""),
        ("ticks", "uint32", 0, "ticks since start"),
        ("skipped", "uint32", 0, "deadlines skipped since start"),
        ("overruns", "uint32", 0, "ticks longer than the period since start"),
        ("log_dropped", "uint32", 0, "ticks the log could not keep (queue full) since start"),
    ),
)

METRICS = CdrType(
    "liva_msgs/msg/FlightMetrics",
    """The paper's indexes (eq. 34-37) of the current mission, accumulated tick by tick on the
daemon (IAE, ITAE per axis; ISCI, IVCI of u_i = F_T,i / K_T,i), once a second and when the mission
ends (final = 1).  e_real is eta_true - r on a simulated backend (truth = 1), else eta_hat - r.""",
    (
        ("t_mission", "float64", 0, "mission time of the last tick counted [s]"),
        ("mission_s", "float64", 0, "mission length counted so far [s]"),
        ("iae", "float64", 6, "eq. 34 [m s, rad s]"),
        ("itae", "float64", 6, "eq. 35 [m s^2, rad s^2]"),
        ("isci", "float64", 0, "eq. 36 (with dt)"),
        ("ivci", "float64", 0, "eq. 37"),
        ("rate_hz", "float64", 0, "control rate"),
        ("mission", "uint32", 0, "mission number since the daemon started (1, 2, ...)"),
        ("ticks", "uint32", 0, "ticks counted"),
        ("final", "uint8", 0, "1: the mission has ended (these are its metrics)"),
        ("truth", "uint8", 0, "1: e_real from the true state"),
        ("complete", "uint8", 0, "1: the mission completed (0: aborted or still running)"),
        ("pad", "uint8", 0, ""),
    ),
)

CUSTOM_TYPES = (CONTROL, STATE, TIMING, METRICS)
