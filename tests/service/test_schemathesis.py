"""Schemathesis against the service's own OpenAPI: no 5xx, no response that breaks the schema.

Bounded: at most 20 generated examples per operation. Left out: the endless
``GET /events`` and ``GET /heads/{id}/stream.mjpeg`` streams (test_video.py), and starting calibration runs (each valid one would
drive the head for seconds; runs are tested in test_runs.py).
"""

from __future__ import annotations

import collections
import json

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error, response_schema_conformance


HEAD = "pelco1"
_live = {}


@pytest.fixture(scope="module")
def api_schema(module_harness):
    from calibration.result import result_from_model
    stack = module_harness.stack(("pelco-d",), camera=True)
    sim, live = stack.sim, stack.live
    # an active calibration and a preset, so point/center/goto get past their 409/404
    res = result_from_model(sim.rig.model(), head=HEAD, rms_px=0.1, stations=20)
    live.client.put(f"/heads/{HEAD}/calibration", content=json.dumps(res, default=lambda a: a.tolist()),
                    headers={"Content-Type": "application/json"}).raise_for_status()
    live.client.post(f"/heads/{HEAD}/presets", json={"name": "door", "pan_steps": 10, "tilt_steps": 5})
    _live["live"], _live["sim"] = live, sim
    schema = schemathesis.openapi.from_dict(live.app.openapi())
    yield (schema.exclude(path="/api/v1/events").exclude(path="/api/v1/heads/{head_id}/stream.mjpeg")
           .exclude(method="POST", path="/api/v1/heads/{head_id}/calibrations")
           .exclude(method="POST", path="/api/v1/registrations"))   # starts runs too: the head would stay leased


def test_no_5xx_and_schema_conformance(api_schema):
    live = _live["live"]
    ran = []
    for result in api_schema.get_all_operations():
        op = result.ok()

        @settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        @given(case=op.as_strategy())
        def check(case):
            params = case.path_parameters or {}
            if "head_id" in params and len(ran) % 4:   # mostly the real head, sometimes random ids
                params["head_id"] = HEAD
            if "name" in params and len(ran) % 2:
                params["name"] = "door"
            response = case.call(base_url=live.url, timeout=15)
            case.validate_response(response, checks=[not_a_server_error, response_schema_conformance])
            ran.append((op.method.upper(), op.path, response.status_code))
        check()
    ops = {(m, p) for m, p, _ in ran}
    print(len(ran), "requests over", len(ops), "operations:", dict(collections.Counter(c for *_, c in ran)))
    assert len(ops) >= 25 and any(code < 300 for *_, code in ran)
