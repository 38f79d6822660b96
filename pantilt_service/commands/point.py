"""``pantilt point --config C.toml --head ID --calibration CAL.json --world X Y Z [--pixel U V]``.

Solves the repositioning problem (paper section 4, :mod:`calibration.reposition`)
for a world point (metres, board frame) and a target pixel (default the
principal point) through the head-control core, within the unit's limits and the
head's configured soft limits, nearest to where the head is now; moves there, waits until it has
stopped and prints JSON with the steps, the angles (degrees, through the
calibration) and the predicted pixel and its error.
"""

from __future__ import annotations

import argparse
import json
import math

from calibration.errors import ConfigError, PanTiltError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the service configuration (TOML)")
    p.add_argument("--head", required=True, help="a configured head's id")
    p.add_argument("--calibration", required=True, metavar="CAL.json", help="the head's calibration result")
    p.add_argument("--world", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"),
                   help="the world point, metres in the board frame")
    p.add_argument("--pixel", type=float, nargs=2, metavar=("U", "V"),
                   help="where it should appear in the image (default: the principal point)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the head to stop (default 60)")
    p.add_argument("--dry-run", action="store_true", help="solve and print, but don't move")


def run(args) -> int:
    from calibration.result import read_result

    from ..config_file import load_config
    from ..core.commands import Point
    from .local import CLI_META, cli_principal, local_core

    config = load_config(args.config)
    head = config.head(args.head)
    if not all(math.isfinite(v) for v in args.world):
        raise ConfigError("--world must be three finite numbers (metres)", "world")
    if args.pixel is not None and not all(math.isfinite(v) for v in args.pixel):
        raise ConfigError("--pixel must be two finite numbers", "pixel")
    if not args.timeout > 0:
        raise ConfigError("--timeout must be positive", "timeout")
    result = read_result(args.calibration)

    cmd = Point(tuple(args.world), None if args.pixel is None else tuple(args.pixel), move=not args.dry_run)
    with local_core(config, head.id) as core:
        control, service = core.control, core.service
        w = service.worker(head.id)
        # the file's calibration is the one the core points with (within the limits the service keeps to),
        # through the checks REST's upload makes
        control.upload_calibration(head.id, result, cli_principal(), CLI_META, source=str(args.calibration))
        model = service.model(head.id)
        current = w.wait_idle(args.timeout)
        out = control.execute_sync(head.id, cmd, cli_principal(), CLI_META)
        final = w.wait_idle(args.timeout) if not args.dry_run else current
    target = (out.pan.steps, out.tilt.steps)
    pan, tilt = model.angles_from_steps(target[0], target[1])
    fpan, ftilt = model.angles_from_steps(final[0], final[1])
    report = {
        "head": head.id,
        "pan": {"steps": int(target[0]), "deg": round(math.degrees(float(pan)), 6)},
        "tilt": {"steps": int(target[1]), "deg": round(math.degrees(float(tilt)), 6)},
        "predicted_pixel": [round(float(v), 4) for v in out.predicted_pixel],
        "target_pixel": [round(float(v), 4) for v in out.target_pixel],
        "error_px": round(float(out.error_px), 4),
        "branch": out.branch,
        "outside_coverage": bool(out.outside_coverage),   # the pixel is past where the calibration saw corners
        "world": [float(v) for v in args.world],
        "from_steps": [int(current[0]), int(current[1])],
        "final": {"pan": {"steps": int(final[0]), "deg": round(math.degrees(float(fpan)), 6)},
                  "tilt": {"steps": int(final[1]), "deg": round(math.degrees(float(ftilt)), 6)}},
        "moved": not args.dry_run,
    }
    print(json.dumps(report))
    if not args.dry_run and (final[0], final[1]) != target:
        raise PanTiltError(f"the head stopped at ({final[0]}, {final[1]}) steps, not at the target "
                           f"({target[0]}, {target[1]})")
    return 0
