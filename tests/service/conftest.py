"""Service test fixtures, on the shared harness (tests/harness.py): the real simulator over TCP, the
real app under uvicorn, a real SQLite file.

- ``sim_factory(protocol="pelco-d", camera=True, **head_overrides) -> Sim``: a running simulator
  (``.sim``, ``.url``, ``.camera_url``, ``.rig``, ``.true_steps()``).
- ``serve_factory(config, db_path) -> Live``: ``create_app`` under uvicorn on 127.0.0.1:0 in a thread;
  ``.url``, ``.client`` (httpx, base URL ``.../api/v1``), ``.app``, ``.stop()``.
- ``stack_factory(protocols=("pelco-d",), **options) -> Stack``: simulators + service (+ doors), connected.
- ``make_config(sims, tokens=None, **server) -> Config``.
- ``truth_result(sim, head) -> dict``: the rig's true model as a calibration result.
Everything started is stopped at teardown.
"""

from __future__ import annotations

import pytest

from tests.harness import (HEAD_IDS, RIG_DIR, RIG_FILES, Harness, Live, Sim, SimPool, Stack,  # noqa: F401 (re-exported)
                           make_config, truth_result, wait_for)


@pytest.fixture
def test_harness(tmp_path):
    h = Harness(tmp_path)
    yield h
    h.close()


@pytest.fixture
def sim_factory(test_harness):
    return test_harness.pool     # callable as Harness.sim; ``.started``: the simulators, to add one started by hand


@pytest.fixture
def config_factory():
    return make_config


@pytest.fixture
def serve_factory(test_harness):
    return test_harness.serve


@pytest.fixture
def stack_factory(test_harness):
    return test_harness.stack
