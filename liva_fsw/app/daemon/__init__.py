"""The flight daemon (``liva-fsw run``): the control loop and its parts, on the backend it is
given (never the simulator by name).  See loop.py for the loop and the list of parts.

The loop (and with it numba and the compiled core) is imported on first use of one of its names,
so a command that needs only a part (``liva-fsw gcs`` needs commands.py) does not pay for it."""
from liva_fsw.app.daemon.clock import RealClock, SteppedClock, new_event_loop
from liva_fsw.app.daemon.commands import CommandError
from liva_fsw.app.daemon.stats import LoopStats

__all__ = ["Daemon", "run_daemon", "new_event_loop", "EXIT_OK", "EXIT_ERROR", "EXIT_CONFIG", "EXIT_NOT_NEUTRAL",
           "CommandError", "LoopStats", "RealClock", "SteppedClock"]

_FROM_LOOP = ("Daemon", "run_daemon", "EXIT_OK", "EXIT_ERROR", "EXIT_CONFIG", "EXIT_NOT_NEUTRAL")


def __getattr__(name: str):
    if name in _FROM_LOOP:
        from liva_fsw.app.daemon import loop
        return getattr(loop, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
