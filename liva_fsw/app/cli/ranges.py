"""Range-checked numeric command-line options, with the config's rules and messages.

``p.add_argument("--duration", type=bounded("--duration", 0.0, 86400.0, lo_open=True))``: a value
outside the bounds (or not a finite number) is a usage error naming the option, the value and
what is allowed (the unit comes from the option's name, like the config's keys), printed by
argparse with exit status 2 -- never a traceback from deep inside a command.
"""
from __future__ import annotations

import argparse
import math

from liva_fsw.core.config import unit_of


def bounded(name: str, lo: float | None = None, hi: float | None = None, *, integer: bool = False,
            lo_open: bool = False, hi_open: bool = False, unit: str | None = None):
    """An argparse ``type`` that accepts a finite number (an integer with ``integer``) in
    [lo, hi] (open ends with ``lo_open``/``hi_open``)."""
    u = unit if unit is not None else unit_of(name.lstrip("-").replace("-", "_"))

    def allowed() -> str:
        lo_s = "(-inf" if lo is None else ("(" if lo_open else "[") + f"{lo:g}"
        hi_s = "inf)" if hi is None else f"{hi:g}" + (")" if hi_open else "]")
        return f"{'an integer' if integer else 'a number'} in {lo_s}, {hi_s}" + (f" {u}" if u else "")

    def parse(text: str):
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {allowed()}") from None
        if not integer and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r} is not {allowed()}")
        bad_lo = lo is not None and (v <= lo if lo_open else v < lo)
        bad_hi = hi is not None and (v >= hi if hi_open else v > hi)
        if bad_lo or bad_hi:
            raise argparse.ArgumentTypeError(f"{text} is outside the allowed range: {allowed()}")
        return v

    parse.__name__ = name          # argparse says "invalid <name> value" with this
    return parse
