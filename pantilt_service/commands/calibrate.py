"""``pantilt calibrate --config C.toml --head ID --out CAL.json [--pan-range DEG DEG] [--tilt-range DEG DEG]
[--stations N] [--intrinsics CAL.json]``.

Drives a whole automated calibration run on a configured head (move, settle,
capture, detect, solve: :func:`pantilt_service.calibration_run.run_calibration`),
shows a progress bar on stderr, writes the result (spec section 4) atomically
and prints a one-line summary. Exits non-zero with the reason when the run
can't succeed.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from calibration.errors import ConfigError

DEFAULT_STATIONS = 25


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the service configuration (TOML)")
    p.add_argument("--head", required=True, help="a configured head's id")
    p.add_argument("--out", required=True, help="where to write the calibration result (JSON)")
    p.add_argument("--pan-range", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="pan range in degrees (default -40 40, narrowed to the head's limits)")
    p.add_argument("--tilt-range", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="tilt range in degrees (default -30 30, narrowed to the head's limits)")
    p.add_argument("--stations", type=int, default=DEFAULT_STATIONS,
                   help=f"number of stations (default {DEFAULT_STATIONS}, at least 9)")
    p.add_argument("--intrinsics", metavar="CAL.json",
                   help="keep K and distortion from this earlier calibration instead of estimating them")
    p.add_argument("--settle", type=float, default=0.3, metavar="S",
                   help="seconds to wait after each move before capturing (default 0.3)")
    p.add_argument("--min-corners", type=int, default=12,
                   help="skip stations that see fewer board corners (default 12)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from calibration.result import read_result, write_result
    from drivers.camera import open_camera
    from drivers.registry import open_unit

    from ..calibration_run import default_ranges_deg, effective_limits, plan_from_ranges, run_calibration, summary
    from ..config import load_config

    head = load_config(args.config).head(args.head)
    if head.camera is None:
        raise ConfigError(f"head '{head.id}' has no camera configured: calibration needs one "
                          "(heads.camera: a snapshot URL, a stream URL or a V4L2 index)", "heads.camera")
    for name, r in (("--pan-range", args.pan_range), ("--tilt-range", args.tilt_range)):
        if r is not None and not all(math.isfinite(v) for v in r):
            raise ConfigError(f"{name} must be two finite numbers of degrees", name)
    if not args.settle >= 0:
        raise ConfigError("--settle must not be negative", "settle")
    out = Path(args.out)
    if out.parent and not out.parent.exists():
        raise ConfigError(f"the directory of --out ({out.parent}) does not exist", "out")
    intrinsics = read_result(args.intrinsics) if args.intrinsics else None

    bar = None
    if not args.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=100, file=sys.stderr, unit="%", bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} [{elapsed}]{postfix}",
                   desc=f"calibrating {head.id}")

    def on_event(ev: dict) -> None:
        if bar is None:
            return
        kind = ev["type"]
        if kind in ("station", "skipped"):
            note = f"station {ev['index'] + 1}: {ev['corners']} corners" + (" (skipped)" if kind == "skipped" else "")
        elif kind == "solving":
            note = ev.get("message") or "solving"
        elif kind == "failed":
            note = "failed"
        else:
            note = "done"
        bar.n = round(100 * float(ev.get("progress", 0.0)), 1)
        bar.set_postfix_str(note[:60], refresh=False)
        bar.refresh()

    unit = open_unit(head)
    camera = None
    try:
        unit.open()
        limits = effective_limits(unit.limits(), head.limits)
        default_pan, default_tilt = default_ranges_deg(limits, unit.resolution())
        plan = plan_from_ranges(args.pan_range or default_pan, args.tilt_range or default_tilt, args.stations,
                                unit.resolution())
        # refuse ranges beyond the limits before the camera is even opened
        plan.check_limits(limits)
        camera = open_camera(head.camera)
        result = run_calibration(unit, camera, head.board, plan, head_id=head.id, intrinsics=intrinsics,
                                 on_event=on_event, settle_s=args.settle, min_corners=args.min_corners,
                                 soft_limits=head.limits)
    finally:
        if bar is not None:
            bar.close()
        if camera is not None and hasattr(camera, "close"):
            camera.close()
        unit.close()
    write_result(out, result)
    print(f"{summary(result)}; written to {out}")
    # what the fit noticed goes to stderr, so stdout stays the one line scripts read
    check = result.get("model_check") or {}
    if isinstance(check, dict) and not check.get("ok", True) and check.get("message"):
        print(f"model check: {check['message']}", file=sys.stderr)
    for w in result.get("warnings") or []:
        print(f"warning: {w}", file=sys.stderr)
    return 0
