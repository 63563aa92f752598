"""``liva-fsw calib camera board|run``: camera intrinsics and distortion from ChArUco board views
(the calibration itself: :mod:`liva_fsw.calib.intrinsics`).

* ``board`` -- a printable ChArUco board (PNG, or PDF with ``--pdf`` / a ``.pdf`` name)
* ``run``   -- calibrate from a folder of board images and write a camera file; exit code 3 when
  the calibration is refused (the reason on stderr), 2 when the folder is missing.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from liva_fsw.app.cli.ranges import bounded


def _parse_squares(text: str) -> tuple[int, int]:
    try:
        a, b = text.lower().split("x")
        return int(a), int(b)
    except ValueError:
        raise SystemExit(f"liva-fsw calib camera: --squares must look like 7x5, got {text!r}") from None


def _spec(args):
    from liva_fsw.calib.intrinsics import BoardSpec
    sx, sy = _parse_squares(args.squares)
    try:
        return BoardSpec(sx, sy, args.square_mm / 1000.0, args.marker_mm / 1000.0, args.dictionary)
    except ValueError as exc:
        raise SystemExit(f"liva-fsw calib camera: {exc}") from None


def cmd_board(args) -> int:
    from liva_fsw.calib.intrinsics import write_board
    spec = _spec(args)
    img = write_board(spec, args.out, args.dpi, args.pdf)
    out = Path(args.out)
    print(f"board {spec.squares_x}x{spec.squares_y}, squares {spec.square_m * 1000:g} mm, markers "
          f"{spec.marker_m * 1000:g} mm ({spec.dictionary}): {out} ({img.shape[1]}x{img.shape[0]} px at {args.dpi} dpi; "
          f"print at 100% and measure a square)")
    return 0


def cmd_run(args) -> int:
    import cv2
    from liva_fsw.calib.intrinsics import CalibrationRefused, calibrate_charuco
    from liva_fsw.drivers.camera_model import CameraModel, load_camera
    folder = Path(args.images)
    if not folder.is_dir():
        print(f"liva-fsw calib camera: {folder} is not a folder of images", file=sys.stderr)
        return 2
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"))
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in files]
    mount = load_camera(args.mount_from)
    try:
        res = calibrate_charuco(images, _spec(args), names=[p.name for p in files], min_views=args.min_views,
                                min_corners=args.min_corners, max_rms_px=args.max_rms_px)
    except CalibrationRefused as exc:
        print(f"liva-fsw calib camera: calibration refused: {exc}", file=sys.stderr)
        return 3
    cam = CameraModel(res.image_size[0], res.image_size[1], res.K, res.dist, mount.mount_position, mount.mount_R,
                      res.rms_px, str(args.out))
    header = (f"Written by liva-fsw calib camera run from {len(res.views_used)} views in {folder}\n"
              f"reprojection error {res.rms_px:.3f} px RMS; 1-sigma fx {res.std_intrinsics[0]:.2f} px, "
              f"fy {res.std_intrinsics[1]:.2f} px, cx {res.std_intrinsics[2]:.2f} px, cy {res.std_intrinsics[3]:.2f} px\n"
              f"board tilts {min(res.tilts_deg):.0f}-{max(res.tilts_deg):.0f} deg, image coverage {res.coverage:.0%}\n"
              f"[mount] copied from {mount.source}")
    Path(args.out).write_text(cam.to_toml(header))
    print(f"calibrated {res.image_size[0]}x{res.image_size[1]} from {len(res.views_used)} views "
          f"({len(res.rejected)} rejected): RMS {res.rms_px:.3f} px, fx {res.K[0, 0]:.2f} fy {res.K[1, 1]:.2f} "
          f"cx {res.K[0, 2]:.2f} cy {res.K[1, 2]:.2f}, dist {np.round(res.dist, 5).tolist()} -> {args.out}")
    for name, why in res.rejected.items():
        print(f"  rejected {name}: {why}")
    return 0


def _board_args(p) -> None:
    p.add_argument("--squares", default="7x5", help="squares across x down (default 7x5)")
    p.add_argument("--square-mm", type=bounded("--square-mm", 1.0, 1000.0), default=40.0, help="chessboard square side (default 40 mm)")
    p.add_argument("--marker-mm", type=bounded("--marker-mm", 1.0, 1000.0), default=30.0, help="ArUco marker side (default 30 mm)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ArUco dictionary (default DICT_5X5_100)")


def register(sub) -> None:
    p = sub.add_parser("camera", help="camera intrinsics and distortion from ChArUco views")
    csub = p.add_subparsers(dest="camera_command", metavar="STEP")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    b = csub.add_parser("board", help="write a printable ChArUco board (PNG, or PDF with --pdf / .pdf)")
    _board_args(b)
    b.add_argument("--dpi", type=bounded("--dpi", 50.0, 2400.0), default=300.0)
    b.add_argument("--pdf", action="store_true", help="also write a PDF next to the PNG")
    b.add_argument("-o", "--out", required=True)
    b.set_defaults(func=cmd_board)
    r = csub.add_parser("run", help="calibrate from a folder of board images and write a camera file")
    _board_args(r)
    r.add_argument("--images", required=True, help="folder of views of the board (taken underwater)")
    r.add_argument("--min-views", type=bounded("--min-views", 1, 10000, integer=True), default=12)
    r.add_argument("--min-corners", type=bounded("--min-corners", 4, 10000, integer=True), default=12, help="ChArUco corners a view needs (default 12)")
    r.add_argument("--max-rms-px", type=bounded("--max-rms-px", 0.0, 100.0, lo_open=True), default=1.0)
    r.add_argument("--mount-from", help="camera file whose [mount] to copy (default: the shipped camera.toml)")
    r.add_argument("-o", "--out", required=True, help="camera file to write (TOML)")
    r.set_defaults(func=cmd_run)
