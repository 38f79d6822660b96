"""``pantilt calibrate --config C.toml --head ID --out CAL.json [--pan-range DEG DEG] [--tilt-range DEG DEG]
[--stations N] [--intrinsics CAL.json]``.

Drives a whole automated calibration run on a configured head (move, settle,
capture, detect, solve: :func:`pantilt_service.core.runs.calibration_procedure.run_calibration`),
started through the core's one run-start path (:func:`pantilt_service.core.runs.start_run`),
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

    from ..core.runs.calibration_procedure import summary
    from ..config_file import load_config
    from ..core.commands import StartRun
    from ..core.errors import CalibrationError
    from .local import CLI_META, cli_principal, local_core

    config = load_config(args.config)
    head = config.head(args.head)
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
    rid = None

    def on_event(event: dict) -> None:
        if bar is None or event.get("type") != "calibration" or event.get("run") != rid:
            return
        ev = event["event"]
        kind = ev["type"]
        if kind in ("started", "finished"):
            return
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

    try:
        with local_core(config, head.id) as core:
            control, service = core.control, core.service
            kept = None
            if intrinsics is not None:   # the run keeps a stored calibration's intrinsics: store the file's,
                # through the checks REST's upload makes (another head's camera is not this one's)
                kept = control.upload_calibration(head.id, intrinsics, cli_principal(), CLI_META, activate=False,
                                                  source=str(args.intrinsics))["id"]
            control.listen(on_event)
            # the one run-start path the API uses too: camera, plan from ranges within the limits, intrinsics
            start = StartRun(pan_range_deg=None if args.pan_range is None else tuple(args.pan_range),
                             tilt_range_deg=None if args.tilt_range is None else tuple(args.tilt_range),
                             stations=args.stations, intrinsics_from=kept, settle_s=args.settle,
                             min_corners=args.min_corners)
            rid = control.execute_sync(head.id, start, cli_principal(), CLI_META, timeout=60.0).run_id
            service.runs[rid].thread.join()
            run = service.store.get_run(rid)
            if run["state"] != "succeeded":
                raise CalibrationError(run["error"] or f"the calibration run {run['state']}")
            result = service.store.get_calibration(run["calibration"])["result"]
    finally:
        if bar is not None:
            bar.close()
    if args.intrinsics:
        result["intrinsics_from"] = str(args.intrinsics)
    write_result(out, result)
    print(f"{summary(result)}; written to {out}")
    # what the fit noticed goes to stderr, so stdout stays the one line scripts read
    check = result.get("model_check") or {}
    if isinstance(check, dict) and not check.get("ok", True) and check.get("message"):
        print(f"model check: {check['message']}", file=sys.stderr)
    for w in result.get("warnings") or []:
        print(f"warning: {w}", file=sys.stderr)
    return 0
