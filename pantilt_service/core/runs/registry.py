"""The run kinds, as a table: each kind's name, how it starts, and what its run's result is.

A kind is one module beside :mod:`.job` (its ``start`` and its job's ``work``); adding one is a module and
a row here. The API's schemas read :data:`KIND_NAMES`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from .calibrate import NAME as CALIBRATE, result as calibrate_result, start as calibrate_start
from .register import NAME as REGISTER, result as register_result, start_registration
from .verify import NAME as VERIFY, result as verify_result, start_verification


@dataclass(frozen=True)
class RunKind:
    name: str
    start: Callable[..., str]              # start(svc, head_id, cmd, who, *, extra, **options) -> run id
    result: Callable[..., dict | None]     # result(svc, run_row) -> the run's result, or None


KINDS: dict[str, RunKind] = {k.name: k for k in (
    RunKind(CALIBRATE, calibrate_start, calibrate_result),
    RunKind(VERIFY, start_verification, verify_result),
    RunKind(REGISTER, start_registration, register_result),
)}
KIND_NAMES: tuple[str, ...] = tuple(KINDS)


def kind_of(run: dict) -> str:
    params = run.get("params")
    return params.get("kind", CALIBRATE) if isinstance(params, dict) else CALIBRATE


def start_run(svc, head_id: str, cmd, who: str, *, extra: dict | None = None, **options) -> str:
    """Start the run ``cmd`` (a ``StartRun``) on ``head_id`` for ``who``: the one way a run is started (REST, the
    CLI, the scheduler, any door); its id. Refusals raise before the head is leased or moved.

    ``extra``: more to record in the run's params (what started it: a schedule's index and trigger).
    ``options``: a kind's own (verify: ``stations_at``).
    """
    return KINDS[cmd.kind].start(svc, head_id, cmd, who, extra=extra, **options)


def run_view(svc, rid: str) -> dict:
    """A run as the API shows it (RunOut): the stored row, the live progress, the result once there is one."""
    run = svc.store.get_run(rid)
    job = svc.runs.get(rid)
    if job is not None and run["state"] == "running":
        run["progress"] = max(run["progress"], job.progress)
    if job is not None and job.ended is not None and run["state"] in ("queued", "running"):
        # the job ended but the database took no record of it (a write failed): say what happened
        run["state"], run["error"], run["halted"] = job.ended
        run["error"] = f"{run['error']} (not stored: the database refused the run's end)"
    kind = kind_of(run)
    result = KINDS[kind].result(svc, run) if kind in KINDS else None
    return {**{k: run[k] for k in ("id", "head", "state", "progress", "error", "calibration", "created",
                                   "finished", "params", "halted")}, "kind": kind, "result": result}


