"""``asap calibrate intrinsics|handeye``: camera intrinsics from target images, hand-eye from robot poses.

intrinsics: ``--grid COLSxROWS`` is OpenCV's pattern size: inner corners for a chessboard,
circles per row x rows for (a)circles, squares for ChArUco. ``--spacing`` is the square size
or circle spacing in metres (acircles: the row spacing; circles in a row are twice that apart).
The output JSON is a camera file (``calibration.camera.PinholeCamera.load_json`` reads it) with
a ``calibration`` report: RMS and per-view errors, images where the target was not found,
outlier views.

handeye: ``--poses FILE`` holds the robot poses ``T_base_gripper`` (4x4, metres) and either
the target poses ``T_cam_target`` or, with ``--images/--camera/--pattern/--grid/--spacing``,
images (sorted by name, one per robot pose) to measure them from. Formats:
``{"T_base_gripper": [...], "T_cam_target": [...]}`` or a list of per-station objects.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``calibrate`` command group to the ``asap`` subparsers."""
    p = sub.add_parser("calibrate", help="camera intrinsics and hand-eye calibration", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    cal = p.add_subparsers(dest="calibrate_command", metavar="WHAT")
    cal.required = True

    i = cal.add_parser("intrinsics", help="K and distortion from images of a planar target",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _target_args(i, required=True)
    i.add_argument("--images", required=True, help="glob of the images, e.g. 'calib/*.png' (quote it)")
    i.add_argument("--out", type=Path, default=Path("camera.json"), help="camera JSON to write (default camera.json)")
    i.add_argument("--fix-k3", action="store_true", help="keep k3 = 0 (few views / narrow field of view)")
    i.add_argument("--zero-tangent", action="store_true", help="keep p1 = p2 = 0")
    i.add_argument("--outlier-factor", type=float, default=3.0,
                   help="flag views whose RMS exceeds this times the median (default 3)")
    i.add_argument("--drop-outliers", action="store_true", help="recalibrate without the flagged views")
    i.set_defaults(func=_run_intrinsics)

    h = cal.add_parser("handeye", help="camera <-> gripper (eye in hand) or camera <-> base (eye to hand)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    h.add_argument("--poses", required=True, type=Path, help="JSON with T_base_gripper (and T_cam_target)")
    h.add_argument("--setup", choices=("eye_in_hand", "eye_to_hand"), default="eye_in_hand")
    h.add_argument("--method", choices=("tsai", "park", "horaud", "andreff", "daniilidis"), default="park")
    h.add_argument("--images", default=None, help="glob of target images, one per robot pose (sorted by name)")
    h.add_argument("--camera", type=Path, default=None, help="camera JSON for --images")
    _target_args(h, required=False)
    h.add_argument("--out", type=Path, default=Path("handeye.json"), help="result JSON (default handeye.json)")
    h.set_defaults(func=_run_handeye)


def _target_args(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument("--pattern", required=required, choices=("chessboard", "circles", "acircles", "charuco"))
    p.add_argument("--grid", required=required, help="COLSxROWS (see above)")
    p.add_argument("--spacing", required=required, type=float, help="square size / circle spacing (metres)")
    p.add_argument("--marker", type=float, default=None, help="ChArUco marker side (m; default 0.7 x spacing)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco ArUco dictionary (default DICT_5X5_100)")


def _spec(args):
    from calibration.targets import TargetSpec, parse_grid

    cols, rows = parse_grid(args.grid)
    return TargetSpec(args.pattern, cols, rows, args.spacing, marker=args.marker, dictionary=args.dictionary)


def _check_out(path: Path) -> None:
    from common.files import output_file_problem

    bad = output_file_problem(path, "--out")
    if bad:
        raise ValueError(bad)


def _run_intrinsics(args: argparse.Namespace) -> int:
    from calibration.intrinsics import CalibrationError, calibrate_intrinsics, read_images
    from calibration.targets import TargetError

    try:
        _check_out(args.out)
        if args.outlier_factor <= 1:
            raise ValueError(f"--outlier-factor must be > 1, got {args.outlier_factor}")
        spec = _spec(args)
        images, names = read_images(args.images)
        result = calibrate_intrinsics(images, spec, names=names, fix_k3=args.fix_k3, zero_tangent=args.zero_tangent,
                                      outlier_factor=args.outlier_factor, drop_outliers=args.drop_outliers)
        result.save_json(args.out)
    except (CalibrationError, TargetError, ValueError) as exc:
        print(f"asap calibrate intrinsics: error: {exc}", file=sys.stderr)
        return 2
    c = result.camera
    print(f"calibrated {c.width}x{c.height} from {result.n_views} of {len(images)} images: "
          f"fx {c.fx:.3f} fy {c.fy:.3f} cx {c.cx:.3f} cy {c.cy:.3f} px; dist {', '.join(f'{v:.5f}' for v in c.dist)}")
    print(f"RMS reprojection error {result.rms:.4f} px")
    for name, e in result.per_view.items():
        flag = "  <- outlier" if name in result.outliers else ""
        print(f"  {name}: {e:.4f} px{flag}")
    if result.dropped:
        print(f"dropped outlier views and recalibrated: {', '.join(result.dropped)}")
    elif result.outliers:
        print(f"outlier views (kept; --drop-outliers removes them): {', '.join(result.outliers)}")
    if result.not_found:
        print(f"target not found in {len(result.not_found)} images: {', '.join(result.not_found)}")
    print(f"wrote {args.out}")
    return 0


def _run_handeye(args: argparse.Namespace) -> int:
    import numpy as np

    from calibration.camera import CameraError, PinholeCamera
    from calibration.handeye import HandEyeError, calibrate_hand_eye, load_stations
    from calibration.intrinsics import CalibrationError, estimate_target_pose, read_images
    from calibration.targets import TargetError

    try:
        _check_out(args.out)
        robot, target = load_stations(args.poses)
        if args.images is not None:
            if args.camera is None or args.pattern is None or args.grid is None or args.spacing is None:
                raise ValueError("--images needs --camera, --pattern, --grid and --spacing")
            camera = PinholeCamera.load_json(args.camera)
            images, names = read_images(args.images)
            if len(images) != len(robot):
                raise ValueError(f"{len(images)} images but {len(robot)} robot poses in {args.poses}")
            target, keep = [], []
            for k, (im, name) in enumerate(zip(images, names)):
                T = estimate_target_pose(im, _spec(args), camera)
                if T is None:
                    print(f"asap calibrate handeye: target not found in {name}; station skipped", file=sys.stderr)
                    continue
                target.append(T)
                keep.append(k)
            robot = [robot[k] for k in keep]
        elif target is None:
            raise ValueError(f"{args.poses} has no T_cam_target: give them, or --images to measure them")
        result = calibrate_hand_eye(robot, target, setup=args.setup, method=args.method)
        result.save_json(args.out)
    except (HandEyeError, CalibrationError, CameraError, TargetError, ValueError) as exc:
        print(f"asap calibrate handeye: error: {exc}", file=sys.stderr)
        return 2
    np.set_printoptions(precision=6, suppress=True)
    print(f"{result.setup} ({result.method}, {result.n_stations} stations): {result.name} =\n{result.T}")
    print(f"consistency over stations: rotation {result.rotation_residual_deg:.4f} deg RMS, "
          f"translation {1000 * result.translation_residual_m:.3f} mm RMS")
    print(f"wrote {args.out}")
    return 0
