"""``microhook calibrate``: estimate R_CR on the simulated rig and report its error."""

from __future__ import annotations

import argparse
from pathlib import Path

from microhook.robot.calibrate import calibrate_simulated, write_json


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        help="calibrate the camera rotation R_CR from stage moves (simulated rig)",
        description="Least-squares calibration of R_CR from stage moves and the needle tip "
        "seen in the image, run through the rig interfaces on the simulator; reports the "
        "tilt, residuals and the error against the simulator's true R_CR.",
    )
    parser.add_argument("--setup", default="standard", help="setup name or .yaml path")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--needle", default="demo", help="needle: demo, eval or .yaml path")
    parser.add_argument(
        "--no-noise", action="store_true", help="render without sensor noise (optics checks)"
    )
    parser.add_argument("--out", type=Path, required=True, help="output .json file")
    parser.set_defaults(func=_calibrate)


def _calibrate(args: argparse.Namespace) -> int:
    if not args.out.parent.is_dir():
        raise FileNotFoundError(f"--out: directory {args.out.parent} does not exist")
    noise = False if args.no_noise else None
    report = calibrate_simulated(args.setup, args.seed, needle=args.needle, noise=noise)
    write_json(args.out, report)
    sim = report["simulation"]
    rows = "\n".join("  [" + ", ".join(f"{x:+.5f}" for x in row) + "]" for row in report["R_CR"])
    print(f"R_CR =\n{rows}")
    print(
        f"tilt {report['tilt_deg']:.3f} deg (true {sim['true_tilt_deg']:.3f}, error "
        f"{sim['tilt_error_deg']:.3f} deg); rotation error {sim['rotation_error_deg']:.3f} deg; "
        f"residual {report['residual_rms_px']:.3f} px RMS over {len(report['frames'])} poses"
    )
    print(f"wrote {args.out}")
    return 0
