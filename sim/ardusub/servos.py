"""The simulated board's RC channels and servo outputs: RC override, DO_SET_SERVO, and the
passthrough that the 50 Hz task applies to the outputs.

* ``RC_CHANNELS_OVERRIDE`` field semantics: channels 1-8, 65535 = leave unchanged, 0 = release;
  channels 9-16, 0 or 65535 = leave unchanged, 65534 = release; 17-18 are ignored.
* Outputs whose ``SERVOn_FUNCTION`` is ``RCINk`` (51..66) pass RC channel k through (ignoring
  arming); Disabled (0) and RCPassThru (1) outputs send the DO_SET_SERVO value; Motor1..8 (33..40)
  sit at their trim (disarmed, sticks neutral), so do the mount outputs (6, 7, 8); anything else
  sends no pulse.  An output that has never had a source sends no pulse (0).
* ``MAV_CMD_DO_SET_SERVO`` is taken on Disabled, RCPassThru, sprayer (22, 23), gripper (28) and
  RCINk outputs (``AP_ServoRelayEvents::do_set_servo``); on any other output it is refused
  (MAV_RESULT_FAILED) with the STATUSTEXT "ServoRelayEvent: Channel N is already in use", sent
  to every link for every refused command.
* ``RC_OVERRIDE_TIME`` only acts when new RC input arrives: with no RC receiver a released or
  timed-out override keeps the channel's last value.
"""
from __future__ import annotations

import math
import os
from typing import Callable

os.environ.setdefault("MAVLINK20", "1")
import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402


class ServoChannels:
    """RC inputs (18 channels), their overrides and the 16 servo outputs of one boot."""

    def __init__(self):
        self.radio_in = [0] * 18           # RC channel values; 0 = never had a source
        self.override = [0] * 18           # override values; 0 = none
        self.override_t = [0.0] * 18
        self.new_input = False
        self.outputs = np.zeros(16)        # SERVOn output PWM; 0 = no pulse
        self.servo_set = [0] * 16          # DO_SET_SERVO values for Disabled/RCPassThru outputs

    def rc_override(self, fields: list[int], now: float) -> None:
        """An accepted RC_CHANNELS_OVERRIDE's 18 channel fields."""
        for i in range(8):
            v = fields[i]
            if v != 65535:
                self.override[i] = v          # 0 = release
                self.override_t[i] = now
        for i in range(8, 16):
            v = fields[i]
            if v != 0 and v != 65535:
                self.override[i] = 0 if v == 65534 else v
                self.override_t[i] = now
        self.new_input = True

    def neutral_controls(self, now: float) -> None:
        """ArduSub's ``Sub::set_neutral_controls()``: an override of 1500 us on RC channels 1-6."""
        for i in range(6):
            self.override[i] = 1500
            self.override_t[i] = now
        self.new_input = True

    SET_SERVO_OK = frozenset([0, 1, 22, 23, 28, *range(51, 67)])

    def set_servo(self, n: int, pwm: float, function: Callable[[int], int]) -> tuple[int, str | None]:
        """MAV_CMD_DO_SET_SERVO on output ``n``; ``function(n)`` is its SERVOn_FUNCTION.  The
        MAV_RESULT and the STATUSTEXT the board sends with it (None)."""
        if 1 <= n <= 16 and math.isfinite(pwm) and 0 <= pwm <= 65535:
            fn = function(n)
            if fn in self.SET_SERVO_OK:
                self.servo_set[n - 1] = int(pwm)
                # on an RCINk output ArduPilot writes the PWM straight to the output; the
                # passthrough of the next RC update overwrites it
                return mavlink2.MAV_RESULT_ACCEPTED, None
            return mavlink2.MAV_RESULT_FAILED, f"ServoRelayEvent: Channel {n} is already in use"
        return mavlink2.MAV_RESULT_DENIED, None

    def tick(self, now: float, rx: list[int] | None, param: Callable[[str], float],
             functions: list[int] | None = None) -> np.ndarray:
        """One output tick: the RC input update (only when there is new input or a receiver:
        ``rc().read_input()``), then the outputs (``SRV_Channels::output_ch_all()``), returned;
        the caller stores them in :attr:`outputs`.  ``param(name)`` reads the board's parameters."""
        if self.new_input or rx is not None:
            self.new_input = False
            timeout = param("RC_OVERRIDE_TIME")
            for i in range(16):
                has_ovr = self.override[i] > 0 and (timeout < 0 or now - self.override_t[i] < timeout)
                if has_ovr:
                    self.radio_in[i] = self.override[i]
                elif rx is not None and i < len(rx):
                    self.radio_in[i] = int(rx[i])
                # else: no receiver has ever been seen -> the channel keeps its value
        new = self.outputs.copy()
        for n in range(1, 17):
            fn = functions[n - 1] if functions is not None else int(param(f"SERVO{n}_FUNCTION"))
            if 51 <= fn <= 66:
                v = self.radio_in[fn - 51]
                if self.servo_set[n - 1] and not v:
                    v = self.servo_set[n - 1]
                new[n - 1] = v
            elif fn in (0, 1):
                new[n - 1] = self.servo_set[n - 1]
            elif 33 <= fn <= 40 or fn in (6, 7, 8):
                new[n - 1] = param(f"SERVO{n}_TRIM")   # Motor1..8 (disarmed) and mount outputs: trim
            else:
                new[n - 1] = 0
        return new
