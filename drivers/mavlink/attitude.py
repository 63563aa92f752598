"""Attitude and depth from a MAVLink board (ArduSub): the ``mavlink`` attitude source.

The board's ``ATTITUDE`` or ``ATTITUDE_QUATERNION`` and the depth from ``SCALED_PRESSURE*``, on
the same connection as the thruster output when both name the same ``url`` (``link.py``).
"""
from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np

from liva_fsw.core.constants import FRESH_WATER_DENSITY_KG_M3, STANDARD_ATMOSPHERE_PA, STANDARD_GRAVITY_M_S2
from liva_fsw.core.ports import AttitudeSample, AttitudeSource
from liva_fsw.core.rotations import euler_from_quat
from liva_fsw.drivers.mavlink.link import MavLink, acquire_link, link_options, release_link

log = logging.getLogger("liva_fsw.drivers.mavlink")

# A water pressure the depth sensor can report: above 30 kPa (no pool on Earth is lower; a
# Bar30 in air reads ~1013 hPa) and up to 3 MPa (a Bar30's 30 bar range, ~290 m of water).
PRESSURE_VALID_PA = (30_000.0, 3_000_000.0)


class MavlinkAttitude(AttitudeSource):
    """The board's attitude (``ATTITUDE`` or ``ATTITUDE_QUATERNION``) and depth (``SCALED_PRESSURE*``).

    Options: ``url``/``baud``/``gcs_sysid`` (same meaning as for the thrusters; the same url shares
    the connection), ``message`` (``"ATTITUDE"`` | ``"ATTITUDE_QUATERNION"``), ``rate_hz`` (50),
    ``pressure_message`` (``"SCALED_PRESSURE2"``: ArduSub's external depth sensor; ``""`` for none),
    ``pressure_rate_hz`` (10), ``water_density_kg_m3`` (997, fresh water; 1025 for sea water),
    ``surface_pressure_pa`` (101325; or ``"first"`` to take the first reading as the surface).
    Depth = (p - p_surface) / (rho g), positive down (NED z).
    """

    def __init__(self, options: dict | None = None, *, clock=time.monotonic):
        super().__init__(options, clock=clock)
        s = self.option_section()
        self.cfg = link_options(s)
        self.message = s.string("message", "ATTITUDE", choices=("ATTITUDE", "ATTITUDE_QUATERNION"))
        self.rate_hz = s.number("rate_hz", 50.0, lo=0.1, hi=400.0)
        self.pressure_message = s.string("pressure_message", "SCALED_PRESSURE2",
                                         choices=("", "SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3"))
        self.pressure_rate_hz = s.number("pressure_rate_hz", 10.0, lo=0.1, hi=100.0)
        self.water_density = s.number("water_density_kg_m3", FRESH_WATER_DENSITY_KG_M3, lo=900.0, hi=1100.0)
        sp = s.raw("surface_pressure_pa", STANDARD_ATMOSPHERE_PA)
        self.surface_pa = None if sp == "first" else s.number("surface_pressure_pa", STANDARD_ATMOSPHERE_PA, lo=50000, hi=120000)
        self.link: MavLink | None = None
        self._latest: AttitudeSample | None = None
        self._depth: tuple[float, float] | None = None
        self.samples = 0
        self.rejected = 0
        self.pressure_samples = 0
        self.pressure_rejected = 0
        self.pressure_last_bad_hpa: float | None = None
        self._pressure_said = False

    def _open(self) -> None:
        self.link = acquire_link(self.cfg, self.clock)
        try:
            self.link.wait_board(self.cfg["connect_timeout_s"])
            self.link.subscribe(self.message, self._on_attitude)
            self.link.request_stream(self.message, self.rate_hz)
            if self.pressure_message:
                self.link.subscribe(self.pressure_message, self._on_pressure)
                self.link.request_stream(self.pressure_message, self.pressure_rate_hz)
        except BaseException:
            release_link(self.link)
            self.link = None
            raise

    def _close(self) -> None:
        if self.link is not None:
            self.link.remove(self._on_attitude)
            self.link.remove(self._on_pressure)
            release_link(self.link)
            self.link = None

    def _on_attitude(self, m, t: float) -> None:
        rates = np.array([m.rollspeed, m.pitchspeed, m.yawspeed], dtype=float)
        if self.message == "ATTITUDE":
            euler = np.array([m.roll, m.pitch, m.yaw], dtype=float)
        else:
            euler = euler_from_quat((m.q1, m.q2, m.q3, m.q4))       # MAVLink: q1 = w (scalar first)
        if not (np.all(np.isfinite(euler)) and np.all(np.isfinite(rates))):
            self.rejected += 1
            return
        self._latest = AttitudeSample(t=t, euler=euler, rates=rates, t_sensor=m.time_boot_ms / 1000.0)
        self.samples += 1

    def _on_pressure(self, m, t: float) -> None:
        p_pa = float(m.press_abs) * 100.0
        if not (math.isfinite(p_pa) and PRESSURE_VALID_PA[0] <= p_pa <= PRESSURE_VALID_PA[1]):
            # e.g. ArduSub SITL without an external depth sensor: SCALED_PRESSURE2 press_abs ~ -57617 hPa
            self.pressure_rejected += 1
            self.pressure_last_bad_hpa = float(m.press_abs)
            if not self._pressure_said:
                self._pressure_said = True
                log.warning("mavlink: %s press_abs = %g hPa from the board on %s is not a water pressure "
                            "(valid %g..%g hPa): rejected, depth() stays unavailable until a valid one arrives "
                            "(is the depth sensor connected? SITL without one reports such values)",
                            self.pressure_message, float(m.press_abs), self.cfg["url"],
                            PRESSURE_VALID_PA[0] / 100, PRESSURE_VALID_PA[1] / 100)
            return
        if self._pressure_said and self.pressure_samples == 0:
            log.info("mavlink: %s valid again (%g hPa) after %d rejected", self.pressure_message,
                     float(m.press_abs), self.pressure_rejected)
        self.pressure_samples += 1
        if self.surface_pa is None:
            self.surface_pa = p_pa
        self._depth = (t, (p_pa - self.surface_pa) / (self.water_density * STANDARD_GRAVITY_M_S2))

    def latest(self) -> AttitudeSample | None:
        return self._latest

    def depth(self) -> tuple[float, float] | None:
        """(reception time [s], depth [m], positive down) of the newest pressure sample, or None."""
        return self._depth

    def link_ok(self) -> bool:
        return self.link is not None and self.link.ok()

    def stats(self) -> dict[str, Any]:
        return {"samples": self.samples, "rejected": self.rejected, "link_ok": self.link_ok(),
                "rx": self.link.rx_count if self.link else 0, "pressure_message": self.pressure_message,
                "pressure_samples": self.pressure_samples, "pressure_rejected": self.pressure_rejected,
                "pressure_last_bad_hpa": self.pressure_last_bad_hpa}
