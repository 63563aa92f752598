"""Issue 13's benchmarks and start-up: every registered benchmark resolves to a function, the
figures they read exist (CPU time beside wall time), and a ``gcs`` command does not import the
control loop and numba.  No timing is asserted here (the figures are ``liva-fsw bench``'s)."""
import importlib
import math
import subprocess
import sys

import pytest

from liva_fsw.app.cli.bench import BENCHMARKS
from liva_fsw.app.daemon.stats import LoopStats


def test_every_benchmark_resolves_to_a_function():
    for name, target in BENCHMARKS.items():
        module, _, fn = target.partition(":")
        assert callable(getattr(importlib.import_module(module), fn)), name


def test_loop_stats_keep_the_pass_cpu_time_only_when_recording():
    rec = LoopStats(1e-3, record=True)
    rec.add(0.0, 50e-6, 1e-6, 20e-6)
    rec.add(0.0, 60e-6, 2e-6, None)              # a caller without the figure
    assert rec.all_cmp == [50e-6, 60e-6] and rec.all_cpu == [20e-6]
    off = LoopStats(1e-3)
    off.add(0.0, 50e-6, 1e-6, 20e-6)
    assert off.all_cpu == [] and off.ticks == 1


def test_simulate_reports_the_loop_cpu_time():
    from liva_fsw.sim.runner import simulate
    r = simulate("tracking", "hybrid", duration_s=0.2)
    assert math.isfinite(r.cpu_s) and r.cpu_s > 0


@pytest.mark.subprocess
@pytest.mark.parametrize("module", ["liva_fsw.app.telemetry", "liva_fsw.app.cli.gcs", "liva_fsw.app.daemon.commands"])
def test_the_ground_station_side_imports_neither_the_loop_nor_numba(module):
    code = (f"import sys, {module}; "
            "print(sorted(m for m in ('numba', 'liva_fsw.app.daemon.loop', 'liva_fsw.core.pipeline') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_the_daemon_package_still_gives_the_loop_names():
    import liva_fsw.app.daemon as d
    from liva_fsw.app.daemon import loop
    assert d.Daemon is loop.Daemon and d.run_daemon is loop.run_daemon and d.EXIT_OK == loop.EXIT_OK
    with pytest.raises(AttributeError):
        d.no_such_name
