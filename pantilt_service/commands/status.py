"""``pantilt status --config C.toml --head ID``: position, limits and link health as JSON."""

from __future__ import annotations

import argparse
import json
import math


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="the service configuration (TOML)")
    p.add_argument("--head", required=True, help="a configured head's id")


def run(args) -> int:
    from ..config_file import load_config
    from .local import local_core

    config = load_config(args.config)
    head = config.head(args.head)
    with local_core(config, head.id) as core:
        service = core.service
        w = service.worker(head.id)
        s, res, lim, h = w.state(), w.resolution, w.limits, w.health()

    def deg(steps, scale):
        return round(math.degrees(steps * scale), 4)
    pan, tilt = s.pan_steps, s.tilt_steps
    print(json.dumps({
        "head": head.id, "protocol": head.protocol, "port": head.port, "connected": h["connected"],
        "move_status": "MOVING" if s.moving else "IDLE", "moving": s.moving,
        "pan": {"steps": pan, "deg": deg(pan, res.pan)}, "tilt": {"steps": tilt, "deg": deg(tilt, res.tilt)},
        "limits": {"pan_steps": list(lim.pan), "tilt_steps": list(lim.tilt),
                   "pan_deg": [deg(v, res.pan) for v in lim.pan], "tilt_deg": [deg(v, res.tilt) for v in lim.tilt]},
        "resolution_deg": {"pan": math.degrees(res.pan), "tilt": math.degrees(res.tilt)},
        "health": {k: h[k] for k in ("connected", "reconnects", "commands", "errors", "timeouts", "last_error")},
    }, indent=2))
    return 0
