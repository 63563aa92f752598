"""The ``liva-fsw`` command line.

Each subcommand lives in its own module, which exposes ``register(subparsers)``; it adds its
parser and sets ``func`` (called with the parsed arguments, returns an exit code).  Command
modules keep their heavy imports (OpenCV, zenoh, pymavlink, matplotlib) inside the handlers, so
``liva-fsw --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from liva_fsw.core.config import ConfigError

COMMAND_MODULES = [
    "liva_fsw.app.cli.sim",      # sim: the paper's scenarios
    "liva_fsw.app.tune",         # tune: gain optimisation
    "liva_fsw.app.cli.bench",        # bench: performance figures as JSON
    "liva_fsw.app.cli.calib",    # calib: bench and calibration tools
    "liva_fsw.app.cli.run",      # run: the flight daemon
    "liva_fsw.app.cli.gcs",      # gcs: operator commands and telemetry over zenoh
    "liva_fsw.app.cli.log",      # log: flight log metrics, plots, recovery
    "liva_fsw.app.cli.live",     # live: the Foxglove live view (URL, layout, replay)
    "liva_fsw.app.cli.sitl",     # sitl: the real drivers against simulated peers
]


def build_parser() -> argparse.ArgumentParser:
    from liva_fsw import __version__
    p = argparse.ArgumentParser(prog="liva-fsw", description="Flight software of the LIVA AUV.")
    p.add_argument("--version", action="version", version=f"liva-fsw {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"liva-fsw: configuration error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("liva-fsw: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
