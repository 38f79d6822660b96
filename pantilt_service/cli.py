"""``pantilt``: the command line (spec section 5).

Each subcommand is a module in ``pantilt_service/commands/`` with
``add_arguments(parser)`` and ``run(args) -> int``; this file only dispatches,
so that commands import their heavy dependencies only when used. Failures
print one line and exit non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from calibration.errors import PanTiltError

COMMANDS = {
    "serve": "the service and dashboard for a configuration",
    "demo": "simulator + service + dashboard, no hardware or configuration needed",
    "sim": "a simulated head and camera from a rig file",
    "calibrate": "an automated calibration run; writes the result JSON",
    "point": "point a world point at a pixel with a calibration, and move there",
    "move": "move a configured head and wait until it stops",
    "status": "position and health of a configured head",
    "fleet": "the REST API and dashboard for every head on an MQTT broker",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pantilt", description="Drive, calibrate and point pan-tilt camera heads.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, help_text in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        try:
            module = importlib.import_module(f"pantilt_service.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"pantilt_service.commands.{name}":
                raise
            p.set_defaults(_module=None)
            continue
        module.add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args._module is None:
        print(f"pantilt {args.command}: not available in this build", file=sys.stderr)
        return 2
    from .compose import Signalled
    try:
        return int(args._module.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Signalled as s:
        if s.signum == signal.SIGINT:
            return 130
        # everything is down: end as the signal's, as a process without a handler for it would
        signal.signal(s.signum, signal.SIG_DFL)
        signal.raise_signal(s.signum)
        return 128 + s.signum
    except PanTiltError as e:
        print(f"pantilt {args.command}: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"pantilt {args.command}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
