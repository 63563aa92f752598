"""A busy-wait that does not hold the GIL: the last stretch before a control deadline.

The control thread sleeps (an absolute wait) to shortly before its deadline and spins the rest
(clock.py).  Spun in Python, the wait holds the GIL, so the flight log's and zenoh's threads
cannot run while the loop waits, and when one of them asks for the GIL the interpreter makes the
loop drop it and sleep on it.  :func:`spin_for` spins in compiled code with the GIL released,
on the CPU's time-stamp counter (x86-64 only: on other machines, AArch64 for one, the LLVM
cycle counter may not be readable from user space, and :func:`available` is False there so the
caller spins in Python).

Why spin at all: measured on the shared development VM, one control tick costs about 9 us when
the thread never sleeps between ticks and about 45 us when it sleeps a millisecond between them
(the CPU's caches and its state are cold after a sleep); ``spin_us`` trades a core for that.
"""
from __future__ import annotations

import platform
import time

_X86 = platform.machine().lower() in ("x86_64", "amd64")
_kernels = None
_hz: float | None = None


def _load():
    global _kernels
    if _kernels is None:
        from llvmlite import ir
        from numba import njit, types
        from numba.core import cgutils
        from numba.extending import intrinsic

        @intrinsic
        def _rdtsc(typingctx):
            sig = types.uint64()

            def codegen(context, builder, signature, args):
                fnty = ir.FunctionType(ir.IntType(64), [])
                fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.readcyclecounter")
                return builder.call(fn, [])
            return sig, codegen

        @njit(cache=True, nogil=True)
        def tsc():
            return _rdtsc()

        @njit(cache=True, nogil=True)
        def spin_cycles(cycles):
            end = _rdtsc() + cycles
            while _rdtsc() < end:
                pass

        _kernels = (tsc, spin_cycles)
    return _kernels


def available() -> bool:
    """A GIL-free spin is possible here (x86-64, a sane time-stamp counter)."""
    return _X86 and hz() is not None


def hz() -> float | None:
    """The time-stamp counter's rate [1/s], measured once against CLOCK_MONOTONIC (5 ms)."""
    global _hz
    if _hz is None and _X86:
        try:
            tsc, spin_cycles = _load()
            tsc()
            spin_cycles(0)                 # compiled (or loaded from the cache) now, not in a wait
            a0, m0 = tsc(), time.monotonic()
            time.sleep(0.005)
            a1, m1 = tsc(), time.monotonic()
            f = (int(a1) - int(a0)) / (m1 - m0)
            _hz = f if 1e8 < f < 1e11 else None
        except Exception:          # no intrinsic, no compiler: the caller spins in Python
            _hz = None
    return _hz


def spin_for(seconds: float) -> None:
    """Busy-wait about ``seconds`` with the GIL released (only if :func:`available`)."""
    if seconds > 0:
        _load()[1](int(seconds * _hz))
