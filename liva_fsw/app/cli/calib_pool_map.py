"""``liva-fsw calib pool-map``: make the pool map file and the printable marker sheets.

* ``liva-fsw calib pool-map grid --out pool_map.toml [--side-mm 250 --spacing-m 0.5 ...]`` writes
  the map file of a regular floor grid (plus a row on each wall unless ``--no-walls``);
* ``liva-fsw calib pool-map sheets --map pool_map.toml --out-dir sheets/ [--pdf]`` writes one
  true-scale PNG per marker (and one multi-page PDF with ``--pdf``), each with its id, its place in
  the pool and a 100 mm scale bar to check the print (:mod:`liva_fsw.calib.pool_map`).

Print at 100 % ("actual size"), check the scale bar, laminate, and lay every sheet where the map
file says -- the file is the truth the mapper localises against.

Exit status: 0 done, 2 for anything the user can correct (an argument, the map file, a folder that
does not exist or cannot be written), with one line saying what and where.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

from liva_fsw.app.cli.ranges import bounded
from liva_fsw.calib.pool_map import PAPERS_MM


class UsageError(ValueError):
    """A bad argument: printed as one line, exit status 2."""


def _fail(msg: str) -> int:
    print(f"liva-fsw calib pool-map: {msg}", file=sys.stderr)
    return 2


def _range(text: str, name: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{name}: a range must look like -4.5,4.5 (got {text!r})") from None
    if not (math.isfinite(a) and math.isfinite(b)) or not b > a:
        raise UsageError(f"{name}: range {text!r} needs finite numbers with max > min")
    return a, b


def parse_ids(text: str) -> list[int]:
    """``0-9,12`` -> [0, ..., 9, 12]; every part a non-negative id or an increasing range."""
    want: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        a, dash, b = part.partition("-")
        if not a.isdigit() or (dash and not b.isdigit()):
            raise UsageError(f"--ids: {part!r} is not an id or a range like 5-9 (ids are whole numbers >= 0)")
        lo, hi = int(a), int(b) if dash else int(a)
        if hi < lo:
            raise UsageError(f"--ids: range {part!r} runs backwards (did you mean {hi}-{lo}?)")
        if hi - lo > 100000:
            raise UsageError(f"--ids: range {part!r} is larger than any dictionary")
        want.update(range(lo, hi + 1))
    return sorted(want)


def _writable_folder(path: Path, what: str) -> None:
    d = path if what.endswith("--out-dir") else path.parent
    d = d if str(d) else Path(".")
    if what.endswith("--out-dir"):
        if d.exists() and not d.is_dir():
            raise UsageError(f"{what}: {d} is a file, not a folder")
        parent = d.parent if not d.exists() else d
        if not parent.is_dir():
            raise UsageError(f"{what}: the folder {parent} does not exist (make it first)")
        return
    if not d.is_dir():
        raise UsageError(f"{what}: the folder {d} does not exist (make it first)")
    if path.is_dir():
        raise UsageError(f"{what}: {path} is a folder; give a file name such as {path / 'pool_map.toml'}")


def cmd_grid(args) -> int:
    from liva_fsw.core.config import ConfigError
    from liva_fsw.drivers.pool_map import floor_grid, write_map
    try:
        _writable_folder(Path(args.out), "--out")
        doc = floor_grid(dictionary=args.dictionary, marker_side_m=args.side_mm / 1000.0, spacing_m=args.spacing_m,
                         x_range_m=_range(args.x_range, "--x-range"), y_range_m=_range(args.y_range, "--y-range"),
                         floor_z_m=args.floor_z_m,
                         pool_margin_m=args.pool_margin_m, depth_m=args.depth_m, first_id=args.first_id,
                         wall_markers=not args.no_walls)
        header = (f"Pool map written by: liva-fsw calib pool-map grid --side-mm {args.side_mm:g} --spacing-m "
                  f"{args.spacing_m:g} --x-range {args.x_range} --y-range {args.y_range} --floor-z-m {args.floor_z_m:g} "
                  f"--depth-m {args.depth_m:g}{' --no-walls' if args.no_walls else ''}")
        path = write_map(doc, args.out, header)
    except (ValueError, ConfigError) as exc:
        return _fail(str(exc))
    except OSError as exc:
        return _fail(f"--out: cannot write {args.out}: {exc.strerror or exc}")
    print(f"{len(doc['marker'])} markers ({args.dictionary}, {args.side_mm:g} mm) -> {path}")
    return 0


def cmd_sheets(args) -> int:
    import matplotlib
    matplotlib.use("Agg")
    from liva_fsw.calib.pool_map import write_sheets
    from liva_fsw.core.config import ConfigError
    from liva_fsw.drivers.pool_map import load_map
    try:
        m = load_map(args.map)
        ids = sorted(m.markers)
        if args.ids:
            want = parse_ids(args.ids)
            missing = sorted(set(want) - set(ids))
            if missing:
                shown = ", ".join(map(str, missing[:10])) + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
                raise UsageError(f"--ids: {shown} not in {args.map or 'the shipped pool map'} "
                                 f"(its ids: {ids[0]}-{ids[-1]})")
            ids = want
        out = Path(args.out_dir)
        _writable_folder(out, "--out-dir")
    except (UsageError, ConfigError) as exc:
        return _fail(str(exc))
    try:
        papers = write_sheets(m, ids, out, paper=args.paper, dpi=args.dpi, pdf=args.pdf)
    except OSError as exc:
        return _fail(f"--out-dir: cannot write into {out}: {exc.strerror or exc}")
    print(f"{len(ids)} sheets ({', '.join(sorted(papers))}, {args.dpi:g} dpi) -> {out}"
          + (f" and {out / 'markers.pdf'}" if args.pdf else ""))
    return 0


def register(sub) -> None:
    p = sub.add_parser("pool-map", help="pool map file for a floor grid, and printable marker sheets")
    psub = p.add_subparsers(dest="pool_map_command", metavar="STEP")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    g = psub.add_parser("grid", help="write the map file of a regular floor grid of ArUco markers")
    g.add_argument("--dictionary", default="DICT_4X4_1000")
    g.add_argument("--side-mm", type=bounded("--side-mm", 10.0, 5000.0), default=200.0, help="marker side (the black square), default 200 mm")
    g.add_argument("--spacing-m", type=bounded("--spacing-m", 0.01, 100.0), default=0.35, help="centre-to-centre spacing, default 0.35 m")
    g.add_argument("--x-range", default="-4.55,4.55", help="first,last marker centre along x [m]")
    g.add_argument("--y-range", default="-4.55,4.55", help="first,last marker centre along y [m]")
    g.add_argument("--floor-z-m", type=bounded("--floor-z-m", -100.0, 100.0), default=1.1, help="floor depth in the pool frame (z down) [m]")
    g.add_argument("--depth-m", type=bounded("--depth-m", 0.1, 100.0), default=4.0, help="water depth [m] (surface = floor - depth)")
    g.add_argument("--pool-margin-m", type=bounded("--pool-margin-m", 0.0, 100.0), default=0.45, help="walls this far beyond the outer markers")
    g.add_argument("--first-id", type=bounded("--first-id", 0, 100000, integer=True), default=0)
    g.add_argument("--no-walls", action="store_true", help="no markers on the walls")
    g.add_argument("-o", "--out", required=True, help="map file to write (TOML)")
    g.set_defaults(func=cmd_grid)
    s = psub.add_parser("sheets", help="one true-scale printable sheet per marker (PNG, and PDF with --pdf)")
    s.add_argument("--map", help="map file (default: the shipped pool_map.toml)")
    s.add_argument("--ids", help="only these ids, e.g. 0-9,12")
    s.add_argument("--paper", choices=sorted(PAPERS_MM), help="paper size (default: the smallest that fits)")
    s.add_argument("--dpi", type=bounded("--dpi", 50.0, 2400.0), default=300.0)
    s.add_argument("--pdf", action="store_true", help="also write all sheets into markers.pdf")
    s.add_argument("--out-dir", required=True)
    s.set_defaults(func=cmd_sheets)
