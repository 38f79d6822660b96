"""``pantilt move --config C.toml --head ID (--pan DEG --tilt DEG | --pan-steps N --tilt-steps N)``.

Moves a configured head through the head-control core (the service's rules, one
head, no server) and waits until it has stopped;
prints the final position as JSON. Exits non-zero with the reason when the
move can't be made (a limit, a timeout, the unit unavailable) or the head
stopped somewhere else.
"""

from __future__ import annotations

import argparse
import json
import math

from calibration.errors import ConfigError
from drivers.errors import PanTiltError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the service configuration (TOML)")
    p.add_argument("--head", required=True, help="a configured head's id")
    p.add_argument("--pan", type=float, metavar="DEG", help="pan angle, degrees (nominal resolution)")
    p.add_argument("--tilt", type=float, metavar="DEG", help="tilt angle, degrees (nominal resolution)")
    p.add_argument("--pan-steps", type=int, metavar="N", help="pan position, steps")
    p.add_argument("--tilt-steps", type=int, metavar="N", help="tilt position, steps")
    p.add_argument("--relative", action="store_true", help="move by the amounts instead of to them")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the head to stop (default 60)")


def axes(args):
    """(pan, tilt) as the core's Axis values (None: the axis stays) from the arguments."""
    from ..core.commands import Axis
    out = []
    for axis in ("pan", "tilt"):
        deg, steps = getattr(args, axis), getattr(args, f"{axis}_steps")
        if deg is not None and steps is not None:
            raise ConfigError(f"give --{axis} or --{axis}-steps, not both", axis)
        if deg is not None and not math.isfinite(deg):
            raise ConfigError(f"--{axis} must be a finite number of degrees", axis)
        out.append(None if deg is None and steps is None else Axis(deg=deg, steps=steps))
    if out == [None, None]:
        raise ConfigError("give --pan/--tilt (degrees) or --pan-steps/--tilt-steps", "pan")
    return out[0], out[1]


def run(args) -> int:
    from ..config_file import load_config
    from ..core.commands import Move
    from .local import CLI_META, cli_principal, local_core

    config = load_config(args.config)
    head = config.head(args.head)
    if not args.timeout > 0:
        raise ConfigError("--timeout must be positive", "timeout")
    pan_axis, tilt_axis = axes(args)
    with local_core(config, head.id) as core:
        control, service = core.control, core.service
        w = service.worker(head.id)
        # the same rules as the service's: degrees, the limits (the unit's within the configured ones)
        out = control.execute_sync(head.id, Move(pan_axis, tilt_axis, relative=args.relative), cli_principal(),
                                   CLI_META)
        pan = None if pan_axis is None else out.pan.steps
        tilt = None if tilt_axis is None else out.tilt.steps
        final = w.wait_idle(args.timeout)
        res = w.resolution
    missed = [(a, want, got) for a, want, got in (("pan", pan, final[0]), ("tilt", tilt, final[1]))
              if want is not None and want != got]
    report = {"head": head.id, "pan": {"steps": final[0], "deg": round(math.degrees(final[0] * res.pan), 4)},
              "tilt": {"steps": final[1], "deg": round(math.degrees(final[1] * res.tilt), 4)},
              "target_steps": [pan, tilt]}
    print(json.dumps(report))
    if missed:
        a, want, got = missed[0]
        raise PanTiltError(f"the head stopped at {a} {got} steps, not at the target {want}")
    return 0
