"""The dashboard's files, which the REST door and the fleet front both serve at ``/``."""

from __future__ import annotations

from pathlib import Path

STATIC = Path(__file__).parent / "static"


def mount_dashboard(app) -> None:
    """Serve the dashboard at ``/`` (after every route, which match first)."""
    from fastapi.staticfiles import StaticFiles
    app.mount("/", StaticFiles(directory=STATIC, html=True, check_dir=False), name="dashboard")
