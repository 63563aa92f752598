"""The simulated board's failsafes, as ArduSub 4.6 checks them (``ArduSub/failsafe.cpp``).

* Pilot input (``FS_PILOT_INPUT`` 1 = warn, 2 = warn + disarm; ``FS_PILOT_TIMEOUT`` [s]),
  ``Sub::failsafe_pilot_input_check()`` in the 50 Hz ``Sub::fifty_hz_loop``: when no pilot
  input (override) has arrived for the timeout, the board runs ``set_neutral_controls()`` once
  -- 1500 us on RC channels 1-6, whatever the vehicle's neutral.  **SITL compiles it out**
  (``#if CONFIG_HAL_BOARD != HAL_BOARD_SITL``), so the twin, like SITL, has it off by default;
  the real-board behaviour is the twin's explicit option (``pilot_input_failsafe=True``).  On a
  real board the last pilot input is "at boot" (``last_pilot_input_ms = 0``): with no pilot at
  all it fires ``FS_PILOT_TIMEOUT`` after boot ("Lost manual control", channels 1-6 at 1500 us
  3 s after boot by default), where SITL's RCIN outputs stay at 0 indefinitely.
* GCS (``FS_GCS_ENABLE`` 1 = warn, 2 = disarm, ...), ``Sub::failsafe_gcs_check()`` in the 3 Hz
  loop: nothing until a heartbeat from ``SYSID_MYGCS`` has been seen; then, with none for the
  timeout (``FS_GCS_TIMEOUT`` where the build has it, else the compiled-in 2.5 s), "MYGCS: N,
  heartbeat lost" every 30 s, and the action once -- only when armed; disarming does NOT stop
  passthrough outputs.

:class:`Failsafes` keeps the state and says when a failsafe triggers; the board acts on it.
"""
from __future__ import annotations

import math

FS_GCS_TIMEOUT_S = 2.5          # ArduSub config.h FS_GCS_TIMEOUT_MS, when there is no parameter
GCS_WARN_PERIOD_S = 30.0


class Failsafes:
    """When the GCS and the pilot were last heard, and which failsafe is active."""

    def __init__(self, now: float, *, pilot_input_enabled: bool = False):
        self.pilot_input_enabled = bool(pilot_input_enabled)
        self.last_pilot_input_t = now
        self.last_gcs_t: float | None = None        # never seen a GCS yet
        self.fs_pilot_active = self.pilot_input_enabled   # a real board starts "in failsafe"
        self.fs_gcs_active = False
        self.last_gcs_warn_t = -math.inf

    def gcs_heard(self, now: float) -> None:
        self.last_gcs_t = now

    def pilot_input(self, now: float) -> None:
        self.last_pilot_input_t = now

    def gcs_check(self, now: float, enable: int, timeout_s: float, armed: bool) -> tuple[bool, bool]:
        """(warn now, act now): the periodic "heartbeat lost" warning and the action (once per
        loss, armed only)."""
        if enable == 0 or self.last_gcs_t is None:
            return False, False
        if now - self.last_gcs_t < timeout_s:
            self.fs_gcs_active = False
            return False, False
        warn = now - self.last_gcs_warn_t > GCS_WARN_PERIOD_S
        if warn:
            self.last_gcs_warn_t = now
        if self.fs_gcs_active or not armed:
            return warn, False
        self.fs_gcs_active = True
        return warn, True

    def pilot_input_check(self, now: float, action: int, timeout_s: float) -> bool:
        """True when the pilot-input failsafe triggers now (once per loss; never when the twin
        models SITL, which compiles it out)."""
        if not self.pilot_input_enabled:
            return False
        if action == 0:
            self.fs_pilot_active = False
            return False
        if now < self.last_pilot_input_t + timeout_s:
            self.fs_pilot_active = False
            return False
        if self.fs_pilot_active:
            return False
        self.fs_pilot_active = True
        return True
