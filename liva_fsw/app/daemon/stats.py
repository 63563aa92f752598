"""The control loop's timing statistics: period error, compute time, lateness, overruns and
skipped deadlines, in a ring of the last ``keep`` ticks (all of them with ``record=True``)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class LoopStats:
    period: float
    keep: int = 4096
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    max_late_s: float = 0.0
    max_compute_s: float = 0.0
    record: bool = False
    _err: np.ndarray = field(default=None)
    _cmp: np.ndarray = field(default=None)
    all_err: list = field(default_factory=list)
    all_cmp: list = field(default_factory=list)
    all_late: list = field(default_factory=list)
    all_cpu: list = field(default_factory=list)      # the pass's CPU time on the loop thread (record only)

    def __post_init__(self):
        self._err = np.zeros(self.keep)
        self._cmp = np.zeros(self.keep)

    def add(self, period_err: float, compute: float, late: float, cpu: float | None = None) -> None:
        i = self.ticks % self.keep
        self._err[i] = period_err
        self._cmp[i] = compute
        self.ticks += 1
        if compute > self.period:
            self.overruns += 1
        if late > self.max_late_s:
            self.max_late_s = late
        if compute > self.max_compute_s:
            self.max_compute_s = compute
        if self.record:
            self.all_err.append(period_err)
            self.all_cmp.append(compute)
            self.all_late.append(late)
            if cpu is not None:
                self.all_cpu.append(cpu)

    _cache: tuple = (-math.inf, None)

    def summary_every(self, now: float, interval: float = 1.0) -> dict:
        """The summary, recomputed at most once per ``interval`` (the percentiles cost ~0.2 ms:
        not something to do on the loop thread at the telemetry rate)."""
        t, cached = self._cache
        if cached is None or now - t >= interval:
            cached = self.summary()
            self._cache = (now, cached)
        # the counters are always fresh; only the percentiles may be up to `interval` old
        return {**cached, "ticks": self.ticks, "overruns": self.overruns, "skipped": self.skipped}

    def summary(self) -> dict:
        n = min(self.ticks, self.keep)
        if n == 0:
            return {"ticks": 0, "overruns": 0, "skipped": self.skipped}
        err = np.abs(self._err[:n])
        cmp_ = self._cmp[:n]
        return {
            "ticks": self.ticks, "overruns": self.overruns, "skipped": self.skipped,
            "rate_hz": 1.0 / self.period,
            "period_err_median_us": float(np.median(err) * 1e6),
            "period_err_p99_us": float(np.percentile(err, 99) * 1e6),
            "compute_median_us": float(np.median(cmp_) * 1e6),
            "compute_p99_us": float(np.percentile(cmp_, 99) * 1e6),
            "max_late_us": self.max_late_s * 1e6, "max_compute_us": self.max_compute_s * 1e6,
        }
