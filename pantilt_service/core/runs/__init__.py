"""Runs: the job base (:mod:`.job`), one module per kind (:mod:`.calibrate`, :mod:`.verify`, :mod:`.register`)
with its procedure, and the table of kinds (:mod:`.registry`) that starts them and that the schemas read."""

from .job import RunJob, check_result, check_runnable
from .registry import KIND_NAMES, KINDS, run_view, start_run

__all__ = ["RunJob", "check_result", "check_runnable", "KIND_NAMES", "KINDS", "run_view", "start_run"]
