"""``pantilt status --config C.toml --head ID``: position, limits and link health as JSON."""

from __future__ import annotations

import argparse
import json
import math


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the service configuration (TOML)")
    p.add_argument("--head", required=True, help="a configured head's id")


def run(args) -> int:
    from drivers.registry import open_unit

    from ..config import load_config
    head = load_config(args.config).head(args.head)
    unit = open_unit(head)
    try:
        unit.open()
        res, lim = unit.resolution(), unit.limits()
        pan, tilt = unit.position()
        moving = unit.is_moving()
        h = unit.health()

        def deg(steps, scale):
            return round(math.degrees(steps * scale), 4)
        print(json.dumps({
            "head": head.id, "protocol": head.protocol, "port": head.port, "connected": h.connected,
            "move_status": "MOVING" if moving else "IDLE", "moving": moving,
            "pan": {"steps": pan, "deg": deg(pan, res.pan)}, "tilt": {"steps": tilt, "deg": deg(tilt, res.tilt)},
            "limits": {"pan_steps": list(lim.pan), "tilt_steps": list(lim.tilt),
                       "pan_deg": [deg(v, res.pan) for v in lim.pan], "tilt_deg": [deg(v, res.tilt) for v in lim.tilt]},
            "resolution_deg": {"pan": math.degrees(res.pan), "tilt": math.degrees(res.tilt)},
            "health": {"connected": h.connected, "reconnects": h.reconnects, "commands": h.commands,
                       "errors": h.errors, "timeouts": h.timeouts, "last_error": h.last_error},
        }, indent=2))
        return 0
    finally:
        unit.close()
