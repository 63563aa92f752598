"""Board parameters: reading and setting (verified) over the link, the parameter set the thruster
output wants, the board's originals (saved before the first change, restored on request) and
the warnings that a vehicle is left reconfigured.

ArduSub keeps parameters across reboots (it saves on PARAM_SET), so a board this driver has
reconfigured stays reconfigured: the originals are kept in a JSON file by board identity
(system and component id, not the port) until :meth:`BoardParams.restore` puts them back.
"""
from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np

from liva_fsw.core.ports import DriverError
from liva_fsw.drivers.mavlink.wire import mavlink

log = logging.getLogger("liva_fsw.drivers.mavlink")

# Parameters not every ArduSub has (ArduSub 4.6.0-dev has no FS_GCS_TIMEOUT: its GCS failsafe
# timeout is the compiled-in FS_GCS_TIMEOUT_MS, 2.5 s): set when the board has them, else skipped.
OPTIONAL_PARAMS = ("FS_GCS_TIMEOUT",)
NO_INDEX = 65535                    # PARAM_VALUE.param_index of a reply to a read by name
PARAM_VALUE_WIRE_BYTES = 37         # a MAVLink 2 PARAM_VALUE on the wire (zero-truncated payload)
LIST_SHARE = 0.3                    # ArduPilot sends the list in at most 30 % of a line's bandwidth
# longest parameter-list read worth doing at open() (it is done once per firmware, then cached);
# a slower line (ArduSub's 1363 parameters at 9600 baud: about 3 min) probes by name instead
PARAM_LIST_MAX_S = 30.0


class ParamClient:
    """PARAM_REQUEST_READ / PARAM_SET / PARAM_REQUEST_LIST on one link, answered from the
    PARAM_VALUE messages it receives (the link's I/O thread hands them over)."""

    def __init__(self, link):
        self.link = link
        self._values: dict[str, tuple[float, float]] = {}    # name -> (value, reception time)
        self._by_index: dict[int, str] = {}                  # list replies: index -> name
        self.count: int | None = None                        # the board's parameter count
        self.list_reads = 0
        self.listing = False          # a PARAM_REQUEST_LIST is being answered (the line carries the list)
        self._cv = threading.Condition()
        link.subscribe("PARAM_VALUE", self._on_param_value)

    def _on_param_value(self, m, t: float) -> None:
        with self._cv:
            self._values[m.param_id] = (float(m.param_value), t)
            self.count = int(m.param_count)
            if m.param_index != NO_INDEX and 0 <= m.param_index < m.param_count:
                self._by_index[int(m.param_index)] = m.param_id
            self._cv.notify_all()

    def get(self, name: str, timeout_s: float | None = None, tries: int = 6) -> float | None:
        """The board's value of ``name`` (PARAM_REQUEST_READ, retried), None without a reply."""
        link = self.link
        timeout_s = link.reply_timeout_s() if timeout_s is None else timeout_s
        for _ in range(tries):
            t0 = time.monotonic()
            with self._cv:
                self._values.pop(name, None)
            link.send(mavlink.MAVLink_param_request_read_message(link.target_system, link.target_component,
                                                                 name.encode(), -1))
            with self._cv:
                while name not in self._values and time.monotonic() - t0 < timeout_s:
                    self._cv.wait(0.05)
                if name in self._values:
                    return self._values[name][0]
        return None

    def set_verify(self, name: str, value: float, timeout_s: float | None = None, tries: int = 6) -> bool:
        """PARAM_SET until the board's PARAM_VALUE shows ``value`` (as float32); False if it never does."""
        link = self.link
        timeout_s = link.reply_timeout_s() if timeout_s is None else timeout_s
        want = float(np.float32(value))
        for _ in range(tries):
            t0 = time.monotonic()
            with self._cv:
                self._values.pop(name, None)
            link.send(mavlink.MAVLink_param_set_message(link.target_system, link.target_component, name.encode(),
                                                        want, mavlink.MAV_PARAM_TYPE_REAL32))
            with self._cv:
                while time.monotonic() - t0 < timeout_s:
                    got = self._values.get(name)
                    if got is not None:
                        if float(np.float32(got[0])) == want:
                            return True
                        break
                    self._cv.wait(0.05)
        return False

    def read_names(self, timeout_s: float | None = None, rounds: int = 3) -> set[str] | None:
        """Every parameter name the board has (PARAM_REQUEST_LIST, then the missing indices
        one by one, up to ``rounds`` times); None when the list could not be completed.

        ArduPilot streams the list at up to one PARAM_VALUE per main-loop pass, at most 30 %
        of the link's bandwidth: about 3.4 s for ArduSub's 1363 parameters over TCP/UDP, much
        longer on a slow serial line -- hence the cache (:class:`ParamNameCache`)."""
        self.listing = True
        try:
            return self._read_names(timeout_s, rounds)
        finally:
            self.listing = False

    def list_time_s(self) -> float | None:
        """About how long the board takes to send its whole list on this link (None: count unknown)."""
        if self.count is None:
            return None
        bw = LIST_SHARE * self.link.bytes_per_s if self.link.bytes_per_s else 400 * PARAM_VALUE_WIRE_BYTES
        return self.count * PARAM_VALUE_WIRE_BYTES / bw

    def _read_names(self, timeout_s: float | None, rounds: int) -> set[str] | None:
        link = self.link
        per_msg = PARAM_VALUE_WIRE_BYTES
        idle_s = 2 * link.reply_timeout_s()
        with self._cv:
            self._by_index.clear()
        self.list_reads += 1
        link.send(mavlink.MAVLink_param_request_list_message(link.target_system, link.target_component))
        t0 = time.monotonic()
        last_n, last_change, round_ = -1, t0, 0
        while True:
            now = time.monotonic()
            with self._cv:
                self._cv.wait(0.05)
                n, count = len(self._by_index), self.count
                if count is not None and n >= count:
                    return set(self._by_index.values())
                missing = [i for i in range(count) if i not in self._by_index] if count is not None else []
            if timeout_s is None and count is not None:
                bw = LIST_SHARE * link.bytes_per_s if link.bytes_per_s else 400 * per_msg
                limit = 10.0 + 1.5 * count * per_msg / bw
            else:
                limit = timeout_s if timeout_s is not None else 30.0
            if now - t0 > limit:
                return None
            if n != last_n:
                last_n, last_change = n, now
                continue
            if now - last_change > idle_s:           # the stream stopped short: ask for the gaps
                if round_ >= rounds or count is None:
                    return None
                round_ += 1
                last_change = now
                for i in missing:
                    link.send(mavlink.MAVLink_param_request_read_message(link.target_system, link.target_component,
                                                                         b"", i))


def firmware_key(version) -> str:
    """The board's firmware identity from its AUTOPILOT_VERSION (version, git hash, board)."""
    custom = bytes(int(b) & 0xFF for b in version.flight_custom_version).hex()
    return (f"sw {version.flight_sw_version:#010x} git {custom} board {version.board_version:#x} "
            f"vendor {version.vendor_id:#x} product {version.product_id:#x}")


class ParamNameCache:
    """The parameter names of each firmware seen (JSON, keyed by :func:`firmware_key`): a
    firmware's parameter set is fixed at build time, so the list is read once per firmware."""

    def __init__(self, path: Path | None):
        self.path = Path(path) if path else None

    def _load(self) -> dict:
        if self.path is None:
            return {}
        try:
            return json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            log.warning("mavlink: ignoring an unreadable parameter-name cache %s: %s", self.path, exc)
            return {}

    def get(self, key: str) -> tuple[int, set[str]] | None:
        entry = self._load().get(key)
        if not entry:
            return None
        return int(entry["count"]), set(entry["names"])

    def put(self, key: str, names: set[str]) -> None:
        if self.path is None:
            return
        store = self._load()
        store[key] = {"count": len(names), "names": sorted(names)}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(self.path.suffix + ".tmp")
            tmp.write_text(json.dumps(store, indent=0, sort_keys=True))
            os.replace(tmp, self.path)
        except OSError as exc:
            log.warning("mavlink: cannot write the parameter-name cache %s: %s", self.path, exc)


def board_param_names(link, cache: ParamNameCache) -> tuple[set[str] | None, str]:
    """The names of the board's parameters and where they came from: the cache (by the
    firmware's AUTOPILOT_VERSION; checked against the count the board reports), else one read
    of the list, stored for the next time.  (None, why) when neither works."""
    version = link.request_message("AUTOPILOT_VERSION")
    key = firmware_key(version) if version is not None else None
    if key is not None:
        hit = cache.get(key)
        if hit is not None:
            count, names = hit
            probe = next(iter(sorted(names)))
            if link.params.get(probe, tries=2) is not None and link.params.count == count:
                return names, f"cached for firmware {key}"
            log.info("mavlink: the board reports %s parameters, the cache %d: reading the list again",
                     link.params.count, count)
    if link.params.count is None:                    # learn the count (any reply carries it)
        link.params.get("SYSID_MYGCS", tries=2)
    est = link.params.list_time_s()
    if est is not None and est > PARAM_LIST_MAX_S:
        return None, (f"the parameter list was not read: {link.params.count} parameters would take about "
                      f"{est:.0f} s at {link.baud} baud (more than {PARAM_LIST_MAX_S:g} s)")
    names = link.params.read_names()
    if names is None:
        return None, "the parameter list could not be read completely"
    if key is not None:
        cache.put(key, names)
    return names, ("read from the board" + (f" (firmware {key})" if key else " (no AUTOPILOT_VERSION: not cached)"))


def wanted_params(*, profile: str, rc_channels, servo_outputs, gcs_sysid: int, fs_pilot_input: int,
                  fs_pilot_timeout_s: float, fs_gcs_enable: int, fs_gcs_timeout_s: float) -> dict[str, float]:
    """What the thruster output needs on the board: RC passthrough of each thruster's channel
    (SERVOn_FUNCTION = RCINk, 51..66) and our system id as the GCS for rc-override, and the
    pilot-input and GCS failsafes as the residual guard against a killed process."""
    want: dict[str, float] = {}
    if profile == "rc-override":
        for ch, o in zip(rc_channels, servo_outputs):
            want[f"SERVO{o}_FUNCTION"] = 50 + ch      # RCIN1..16 = 51..66
        want["SYSID_MYGCS"] = gcs_sysid
    want["FS_PILOT_INPUT"] = fs_pilot_input
    want["FS_PILOT_TIMEOUT"] = fs_pilot_timeout_s
    want["FS_GCS_ENABLE"] = fs_gcs_enable
    want["FS_GCS_TIMEOUT"] = fs_gcs_timeout_s
    return want


def board_key(link) -> str:
    # by board identity, not by port: the same board on another device path must find its originals
    return f"system {link.target_system} component {link.target_component}"


class BoardParams:
    """The ``wanted`` parameters on one board: set and verified by :meth:`configure`, with the
    board's originals saved in ``params_file`` first; ``changed`` maps each parameter left
    changed to (original, new)."""

    def __init__(self, params_file: Path, wanted: dict[str, float]):
        self.params_file = Path(params_file)
        self.wanted = dict(wanted)
        self.changed: dict[str, tuple[float, float]] = {}

    def _load_originals(self) -> dict:
        try:
            return json.loads(self.params_file.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise DriverError(f"mavlink: cannot read saved original parameters {self.params_file}: {exc}") from exc

    def _save(self, store: dict) -> None:
        self.params_file.parent.mkdir(parents=True, exist_ok=True)
        self.params_file.write_text(json.dumps(store, indent=1, sort_keys=True))

    def configure(self, link, names: set[str] | None = None) -> None:
        """Set and verify the parameters; the board's originals are saved first (once).
        ``names``: the board's parameter names (None: unknown, an optional parameter is then
        probed by reading it)."""
        store = self._load_originals()
        key = board_key(link)
        originals = store.setdefault(key, {})
        failed = []
        for name, value in self.wanted.items():
            if names is not None and name not in names:
                if name in OPTIONAL_PARAMS:
                    log.info("mavlink: board has no %s (not in its parameter list); skipped", name)
                    continue
                failed.append(f"{name} (the board has no such parameter)")
                continue
            cur = link.params.get(name)
            if cur is None:
                if name in OPTIONAL_PARAMS and names is None:
                    log.info("mavlink: board has no %s; skipped", name)
                    continue
                failed.append(f"{name} (no PARAM_VALUE reply)")
                continue
            if float(np.float32(cur)) == float(np.float32(value)):
                continue
            if name not in originals:
                originals[name] = cur
                self._save(store)
            if link.params.set_verify(name, value):
                self.changed[name] = (originals[name], float(value))
            else:
                failed.append(f"{name}={value:g} (not confirmed by PARAM_VALUE)")
        # a parameter set in an earlier run also counts as "vehicle reconfigured"
        for name, orig in originals.items():
            if name not in self.changed and name in self.wanted:
                self.changed[name] = (orig, float(self.wanted[name]))
        if self.changed:
            log.warning("mavlink: BOARD %s RECONFIGURED for companion control: %s; originals saved in %s "
                        "(MavlinkThrusters.restore_params() puts them back)", key,
                        ", ".join(f"{k} {o:g} -> {n:g}" for k, (o, n) in sorted(self.changed.items())),
                        self.params_file)
        if failed:
            raise DriverError("mavlink: could not set and verify board parameters: " + "; ".join(failed))

    def warn_reconfigured(self, link) -> None:
        log.warning("mavlink: VEHICLE LEFT RECONFIGURED: board %s keeps %s; its originals are in %s "
                    "(restore_params() or restore_on_close = true puts them back)", board_key(link),
                    ", ".join(f"{k}={n:g} (was {o:g})" for k, (o, n) in sorted(self.changed.items())),
                    self.params_file)

    def restore(self, link) -> list[str]:
        """Put back the board's original parameters (set and verified); returns what was restored."""
        store = self._load_originals()
        key = board_key(link)
        originals = store.get(key, {})
        done, failed = [], []
        for name, value in list(originals.items()):
            if link.params.set_verify(name, value):
                done.append(name)
                del originals[name]
                self.changed.pop(name, None)
            else:
                failed.append(name)
        if not originals:
            store.pop(key, None)
        self._save(store)
        log.warning("mavlink: board %s parameters restored: %s", key, ", ".join(done) or "none")
        if failed:
            raise DriverError("mavlink: could not restore " + ", ".join(failed) + f"; originals kept in {self.params_file}")
        return done
