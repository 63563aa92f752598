"""Benchmark "startup": how long ``liva-fsw`` commands take to start, and what they import.

Each command runs ``--repeat`` times (5; 3 with ``--quick``) as a fresh ``python -m liva_fsw``
process; the figures are the median wall time to exit and the median CPU time (user + system)
of the process: on a shared machine the wall time also holds the waits for a core.  ``python -X importtime`` of the same command
gives the import time of its heavy libraries (numba, zenoh, mcap, matplotlib, OpenCV, scipy), so a
command that imports one it does not need shows up.  ``log metrics`` reads a short flight log
written by a 2 s ``run --sim`` made first.  ``gcs status`` runs with nobody answering and a
0.2 s reply timeout: its wall time is start-up, zenoh's session opening (peer mode waits
``scouting/delay``, 0.5 s by default, before it returns the session) and the 0.2 s.
"""
from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HEAVY = ("numba", "zenoh", "mcap", "matplotlib", "cv2", "scipy", "pymavlink", "serial")


def _imports(cmd: list[str]) -> dict:
    p = subprocess.run([sys.executable, "-X", "importtime", "-m", "liva_fsw", *cmd],
                       capture_output=True, text=True)
    total = {}
    for line in p.stderr.splitlines():
        if not line.startswith("import time:"):
            continue
        parts = line.split("|")
        if len(parts) < 3:
            continue
        name = parts[2].strip()
        if name in HEAVY:
            total[name] = round(int(parts[1]) / 1e3, 1)         # cumulative ms
    return total


def _wall(cmd: list[str], n: int) -> tuple[list[float], list[float]]:
    """Wall time and CPU time (user + system, from the child's rusage) of ``n`` runs."""
    walls, cpus = [], []
    for _ in range(n):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "liva_fsw", *cmd], capture_output=True)
        walls.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime))
    return walls, cpus


def bench(args) -> dict:
    n = 3 if getattr(args, "quick", False) else 5
    tmp = Path(tempfile.mkdtemp(prefix="lzs"))
    log = tmp / "short.mcap"
    subprocess.run([sys.executable, "-m", "liva_fsw", "run", "--sim", "--duration", "2", "--quiet",
                    "--no-telemetry", "--log", str(log)], capture_output=True)
    cmds = {
        "--help": ["--help"],
        "gcs --help": ["gcs", "--help"],
        "gcs status (no daemon, --timeout 0.2)": ["gcs", "--timeout", "0.2", "status"],
        "log --help": ["log", "--help"],
        "log metrics": ["log", "metrics", str(log)],
        "sim --duration 0.01": ["sim", "--scenario", "tracking", "--controller", "hybrid", "--duration", "0.01",
                                "--quiet", "--json"],
    }
    out = {"repeat": n, "load_avg_1min_before": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
           "python": sys.version.split()[0]}
    for name, cmd in cmds.items():
        if name == "log metrics" and not log.exists():
            out[name] = {"skipped": "the 2 s run --sim wrote no log"}
            continue
        w, c = _wall(cmd, n)
        out[name] = {"wall_s_median": round(float(np.median(w)), 3), "wall_s_all": [round(x, 3) for x in w],
                     "cpu_s_median": round(float(np.median(c)), 3),
                     "heavy_imports_ms": _imports(cmd)}
    out["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    return out
