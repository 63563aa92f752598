"""``liva-fsw bench``: the project's performance figures, printed as one JSON object.

Each benchmark is a function ``bench_xxx(args) -> dict`` registered in ``BENCHMARKS`` by
"module:function" (imported only when it runs).  Figures are measured here, never asserted in
tests.
"""
from __future__ import annotations

import importlib
import json
import sys

BENCHMARKS: dict[str, str] = {
    "loop": "liva_fsw.app.bench.loop:bench",
    "startup": "liva_fsw.app.bench.startup:bench",
    "log": "liva_fsw.app.bench.log:bench",
    "sim": "liva_fsw.app.bench.core:bench_sim",
    "tick": "liva_fsw.app.bench.core:bench_tick",
    "daemon_tick": "liva_fsw.app.bench.core:bench_daemon_tick",
    "tune": "liva_fsw.app.bench.core:bench_tune",
    "estimator": "liva_fsw.app.bench.core:bench_estimator",
    "thruster_fit": "liva_fsw.app.bench.thruster_fit:bench",
    "imu": "liva_fsw.app.bench.imu:bench",
    "pose": "liva_fsw.app.bench.pose:bench_pose",
    "pose_loop": "liva_fsw.app.bench.pose:bench_pose_loop",
    "mavlink": "liva_fsw.app.bench.mavlink:bench",
    "commands": "liva_fsw.app.bench.commands:bench",
    "sitl": "liva_fsw.app.sitl:bench",
}


def register(sub) -> None:
    p = sub.add_parser("bench", help="measure performance figures and print them as JSON")
    p.add_argument("names", nargs="*", help=f"benchmarks to run (default: all): {', '.join(BENCHMARKS)}")
    p.add_argument("--quick", action="store_true", help="shorter runs (for a smoke test)")
    p.add_argument("--out", help="also write the JSON to this file")
    p.set_defaults(func=run)


def run(args) -> int:
    names = args.names or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"liva-fsw bench: unknown benchmark(s) {unknown}; known: {list(BENCHMARKS)}", file=sys.stderr)
        return 2
    results = {}
    for name in names:
        module, _, fn = BENCHMARKS[name].partition(":")
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        results[name] = getattr(importlib.import_module(module), fn)(args)
    text = json.dumps(results, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return 0
