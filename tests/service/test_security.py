"""Security with tokens configured (viewer, operator, admin, and an admin given only as token_sha256).

Extends ``test_auth.py`` (which sends empty bodies): here every mutating route
of the OpenAPI spec gets a body that WOULD act, and its refusal must come
before any side effect: the unit gets no command (the simulator's true
position and the service's non-poll command counters unchanged), no preset,
calibration, run or audit entry appears or goes. Also: near-miss tokens (the
configured sha256 digest presented as a token, a one-character change, the
query string), no token in any log line at DEBUG (refused requests, 403s,
422s, 413s included), in any response, in the metrics or in the database file;
every mutating route refuses a 2 MiB body with 413 (declared or chunked); and
without tokens no non-loopback listen address is accepted, however it comes.
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from calibration.errors import ConfigError

HEAD = "ptu1"
VIEWER, OPERATOR, ADMIN = "sec-viewer-tok-5f1c2a", "sec-operator-tok-9b77e0", "sec-admin-tok-31d0c4f"
HASHED = "sec-hashed-admin-tok-e8a2"
SECRETS = (VIEWER, OPERATOR, ADMIN, HASHED)
ADMIN_ONLY = {("POST", "/api/v1/heads/{head_id}/calibrations"), ("PUT", "/api/v1/heads/{head_id}/calibration"),
              ("POST", "/api/v1/calibrations/{run_id}/cancel"), ("PUT", "/api/v1/heads/{head_id}/schedules"),
              ("POST", "/api/v1/heads/{head_id}/schedules/{index}/run"), ("POST", "/api/v1/registrations")}
# a body that would do something, for every mutating route; a new route without one fails the test
BODIES = {
    ("POST", "/api/v1/heads/{head_id}/move"): {"pan_steps": 1700, "tilt_steps": -300},
    ("POST", "/api/v1/heads/{head_id}/velocity"): {"pan_deg_s": 20.0, "tilt_deg_s": 5.0, "timeout_s": 5.0},
    ("POST", "/api/v1/heads/{head_id}/halt"): None,
    ("POST", "/api/v1/heads/{head_id}/home"): None,
    ("PUT", "/api/v1/heads/{head_id}/speed"): {"pan_deg_s": 3.0, "tilt_deg_s": 3.0},
    ("POST", "/api/v1/heads/{head_id}/presets"): {"name": "intruder", "pan_steps": -2000, "tilt_steps": 0},
    ("POST", "/api/v1/heads/{head_id}/presets/{name}/goto"): None,
    ("DELETE", "/api/v1/heads/{head_id}/presets/{name}"): None,
    ("POST", "/api/v1/heads/{head_id}/point"): {"world": [0.5, 0.4, 0.0]},
    ("POST", "/api/v1/heads/{head_id}/center"): {"pixel": [100.0, 100.0]},
    ("POST", "/api/v1/heads/{head_id}/calibrations"): {"pan_range_deg": [-10, 10], "tilt_range_deg": [-5, 5],
                                                       "stations": 6, "activate": True},
    ("PUT", "/api/v1/heads/{head_id}/calibration"): "ACTIVATE",
    ("POST", "/api/v1/calibrations/{run_id}/cancel"): None,
    ("POST", "/api/v1/tickets"): None,
    ("PUT", "/api/v1/heads/{head_id}/schedules"): [{"kind": "verify", "every": "30m", "stations": 5}],
    ("POST", "/api/v1/heads/{head_id}/schedules/{index}/run"): None,
    ("POST", "/api/v1/registrations"): {"heads": [HEAD], "stations": 4, "activate": True},
    ("POST", "/api/v1/targets/look"): {"world": [0.5, 0.4, 0.0], "heads": [HEAD]},
    ("POST", "/api/v1/targets/triangulate"): {"observations": [{"head": HEAD, "pixel": [100.0, 100.0]},
                                                                {"head": HEAD, "pixel": [110.0, 100.0]}]},
    ("POST", "/api/v1/targets/ray"): {"head": HEAD, "pixel": [100.0, 100.0], "heads": [HEAD]},
    ("POST", "/api/v1/heads/{head_id}/track"): {"target": "external"},
    ("DELETE", "/api/v1/heads/{head_id}/track"): None,
    ("POST", "/api/v1/heads/{head_id}/track/detections"): {"time": 1.9e9, "pixel": [100.0, 100.0]},
    ("POST", "/api/v1/targets/track"): {"heads": [HEAD, "ptu2"], "target": "external"},
    ("DELETE", "/api/v1/targets/track"): None,
    ("POST", "/api/v1/targets/track/detections"): {"head": HEAD, "time": 1.9e9, "pixel": [100.0, 100.0]},
}
# a ticket changes nothing (viewers need them for event streams); nor do a triangulation and a ray
VIEWER_MAY = {("POST", "/api/v1/tickets"), ("POST", "/api/v1/targets/triangulate"), ("POST", "/api/v1/targets/ray")}   # a ticket changes nothing: viewers need them for event streams
START = (900, 120)         # where the head is parked, so home and any move would show
PRESET = (-1200, 60)       # the stored preset "door"


def _auth(tok):
    return {"Authorization": f"Bearer {tok}"}


def _mutating(app):
    for path, ops in app.openapi()["paths"].items():
        for method in ops:
            if method.upper() in ("POST", "PUT", "DELETE", "PATCH"):
                yield method.upper(), path


@pytest.fixture
def secured(sim_factory, serve_factory, config_factory):
    from pantilt_service.api.routes.calibrations import RESULT_EXAMPLE
    from pantilt_service.config import TokenConfig
    sim = sim_factory("flir-ptu", camera=True, max_speed=20000, acceleration=80000)
    cfg = config_factory([sim], tokens={VIEWER: "viewer", OPERATOR: "operator", ADMIN: "admin"})
    cfg.tokens.append(TokenConfig(role="admin", token_sha256=hashlib.sha256(HASHED.encode()).hexdigest(),
                                  name="hashed-admin"))
    live = serve_factory(cfg, log_level="debug")
    live.sim = sim
    live.wait_connected(HEAD)
    c = live.client
    assert c.post(f"/heads/{HEAD}/move", json={"pan_steps": START[0], "tilt_steps": START[1]},
                  headers=_auth(OPERATOR)).status_code == 202
    r = c.post(f"/heads/{HEAD}/presets", json={"name": "door", "pan_steps": PRESET[0], "tilt_steps": PRESET[1]},
               headers=_auth(OPERATOR))
    assert r.status_code == 201, r.text
    # a stored but not active calibration, so an activation would show
    live.cal_id = live.service.store.add_calibration(HEAD, {**RESULT_EXAMPLE, "head": HEAD}, source="seed",
                                                     activate=False)
    assert sim.sim.head.wait_idle(10)
    live.wait_idle(HEAD)
    return live


def _url(live, path):
    params = {"head_id": HEAD, "name": "door", "run_id": "r-1", "index": "0"}
    return re.sub(r"\{(\w+)\}", lambda m: params[m.group(1)], path)


def _body(live, key):
    b = BODIES[key]
    return {"id": live.cal_id} if b == "ACTIVATE" else b


def _observable(live) -> dict:
    """Everything a refused request must leave as it was."""
    svc = live.service
    m = svc.metrics.commands
    sent = {s.labels["command"]: s.value for metric in m.collect() for s in metric.samples
            if s.name.endswith("_total") and s.labels.get("head") == HEAD and s.labels["command"] != "poll"}
    return {"true_steps": tuple(round(x) for x in live.sim.true_steps()),
            "moving": live.sim.sim.head.moving(time.monotonic()),
            "commands": sent,
            "presets": [(p["name"], p["pan_steps"], p["tilt_steps"]) for p in svc.store.list_presets(HEAD)],
            "calibrations": [c["id"] for c in svc.store.list_calibrations(HEAD)],
            "active": svc.store.active_calibration(HEAD),
            "runs": [r["id"] for r in svc.store.list_runs(HEAD)],
            "audit": len(svc.store.audit_log(None, 1000)),
            "leased": svc.worker(HEAD).leased_by,
            "schedules": svc.store.get_schedules(HEAD),
            "track": live.client.get(f"/heads/{HEAD}/track", headers=_auth(ADMIN)).json(),
            "together": live.client.get("/targets/track", headers=_auth(ADMIN)).text}


def test_every_mutating_route_refuses_before_any_side_effect(secured):
    live = secured
    routes = sorted(set(_mutating(live.app)))
    assert set(routes) == set(BODIES), ("mutating routes and this test's bodies differ; add a body for:",
                                        set(routes) ^ set(BODIES))
    before = _observable(live)
    assert before["true_steps"] == START and before["presets"] == [("door", *PRESET)]
    digest = hashlib.sha256(HASHED.encode()).hexdigest()
    counts = {401: 0, 403: 0}
    with httpx.Client(base_url=live.url, timeout=15) as c:
        for method, path in routes:
            url, body = _url(live, path), _body(live, (method, path))
            needs = "admin" if (method, path) in ADMIN_ONLY else "viewer" if (method, path) in VIEWER_MAY else "operator"
            unauthorized = [
                {},                                             # no token
                _auth("not-a-configured-token"),                # wrong
                _auth(ADMIN[:-1] + ("x" if ADMIN[-1] != "x" else "y")),   # one character off
                _auth(digest),                                  # the config's digest is not the token
                {"Authorization": f"Basic {ADMIN}"},            # not a bearer
                {"Authorization": "Bearer"},                    # empty
            ]
            for headers in unauthorized:
                r = c.request(method, url, json=body, headers=headers)
                assert r.status_code == 401, (method, path, headers, r.status_code, r.text)
                assert r.json()["error"] == "unauthorized"
                counts[401] += 1
            r = c.request(method, url, json=body, params={"token": "not-a-configured-token"})
            assert r.status_code == 401, (method, path, "?token=", r.status_code)
            weak = {"admin": [VIEWER, OPERATOR], "operator": [VIEWER], "viewer": []}[needs]
            for tok in weak:
                r = c.request(method, url, json=body, headers=_auth(tok))
                assert r.status_code == 403, (method, path, tok[:10], r.status_code, r.text)
                assert r.json()["error"] == "forbidden" and needs in r.json()["detail"]
                counts[403] += 1
            # a token in the URL is refused here whatever it is, and doesn't lift a weak header
            for kw in ({"params": {"token": ADMIN}}, {"headers": _auth(VIEWER), "params": {"token": ADMIN}}):
                r = c.request(method, url, json=body, **kw)
                assert r.status_code == 401 and "URL" in r.json()["detail"], (method, path, r.status_code, r.text)
                counts[401] += 1
            time.sleep(0.05)
    time.sleep(0.5)          # a command that slipped through would be on the wire by now
    after = _observable(live)
    assert after == before, {k: (before[k], after[k]) for k in before if before[k] != after[k]}
    print(f"\nrefusals on {len(routes)} mutating routes: {counts}")
    # the same bodies with the right role do act (so the bodies above were ones that would)
    r = live.client.post(f"/heads/{HEAD}/move", json=BODIES[("POST", "/api/v1/heads/{head_id}/move")],
                         headers=_auth(HASHED))
    assert r.status_code == 202, r.text
    assert live.sim.sim.head.wait_idle(10)
    assert tuple(round(x) for x in live.sim.true_steps()) == (1700, -300)


class _Grab(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record):
        if record.name.startswith(("httpx", "httpcore", "websockets.client")):   # the test's own clients
            return
        try:
            self.lines.append(f"{record.name}: {self.format(record)}")
        except Exception as e:       # a record that can't be formatted is itself a finding
            self.lines.append(f"{record.name}: UNFORMATTABLE {e}")


def test_tokens_never_in_logs_responses_metrics_or_database(secured, tmp_path):
    live = secured
    grab = _Grab()
    grab.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    names = ("", "uvicorn", "uvicorn.access", "uvicorn.error", "pantilt", "pantilt.app", "pantilt.heads",
             "pantilt.api", "fastapi", "starlette")
    saved = {n: logging.getLogger(n).level for n in names}
    for n in names:
        logging.getLogger(n).addHandler(grab)
    logging.getLogger("pantilt").setLevel(logging.DEBUG)
    logging.getLogger("").setLevel(logging.DEBUG)
    bodies: list[str] = []
    try:
        with httpx.Client(base_url=live.url + "/api/v1", timeout=15) as c:
            h = f"/heads/{HEAD}"
            reqs = [
                ("GET", h, {"params": {"token": OPERATOR}}),
                ("GET", h, {"params": {"token": "wrong-secret-in-query-77"}}),
                ("GET", "/heads/nope", {"params": {"token": ADMIN}}),                         # 404
                ("POST", h + "/move", {"params": {"token": VIEWER}, "json": {"pan_steps": 1}}),  # 403
                ("POST", h + "/move", {"headers": _auth("wrong-secret-in-header-88"), "json": {"pan_steps": 1}}),
                ("POST", h + "/move", {"headers": _auth(OPERATOR), "json": {"pan_steps": 10 ** 9}}),  # 422 limit
                ("POST", h + "/move", {"headers": _auth(OPERATOR), "json": {"token": OPERATOR}}),     # 422 extra
                ("POST", h + "/move", {"headers": _auth(OPERATOR), "content": b"{not json " + OPERATOR.encode(),
                                       "extra_headers": {"Content-Type": "application/json"}}),
                ("POST", h + "/presets", {"params": {"token": ADMIN}, "content": b"x" * (2 << 20)}),  # 413
                ("PUT", h + "/calibration", {"headers": _auth(HASHED), "json": {"id": "c-999999"}}),  # 404
                ("POST", "/calibrations/r-404/cancel", {"params": {"token": HASHED}}),
                ("GET", "/whoami", {"headers": {"Authorization": f"Bearer {OPERATOR}", "X-Token": ADMIN}}),
                ("GET", "/metrics", {"headers": _auth(VIEWER)}),
            ]
            for method, path, kw in reqs:
                extra = kw.pop("extra_headers", {})
                if extra:
                    kw["headers"] = {**kw.get("headers", {}), **extra}
                r = c.request(method, path, **kw)
                assert r.status_code != 500, (method, path, r.text)
                bodies.append(f"{method} {path} {r.status_code} {dict(r.headers)} {r.text}")
            with c.stream("GET", "/events", params={"token": VIEWER}) as resp:
                assert resp.status_code == 200
            ws_url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog?token=wrong-ws-secret-99"
            from websockets.sync.client import connect
            from websockets.exceptions import ConnectionClosed
            with connect(ws_url) as ws:
                try:
                    ws.send('{"pan": 0.1}')
                    ws.recv(3)
                except ConnectionClosed as e:
                    assert e.rcvd.code == 4401 and "wrong-ws-secret" not in (e.rcvd.reason or "")
            ws_url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
            with connect(ws_url, additional_headers=_auth(OPERATOR)) as ws:     # the header form
                ws.send('{"pan": 0.0, "tilt": 0.0}')
                assert '"ok"' in ws.recv(3)
        time.sleep(0.3)
    finally:
        for n in names:
            logging.getLogger(n).removeHandler(grab)
            logging.getLogger(n).setLevel(saved[n])
    log_text = "\n".join(grab.lines)
    assert "/api/v1/heads/ptu1" in log_text, "the access log is not captured, so this test could not fail"
    assert "token=***" in log_text
    resp_text = "\n".join(bodies)
    secrets = SECRETS + ("wrong-secret-in-query-77", "wrong-secret-in-header-88", "wrong-ws-secret-99")
    for s in secrets:
        assert s not in log_text, f"token {s[:8]}... in a log line: " + next(
            line for line in grab.lines if s in line)[:300]
        assert s not in resp_text, f"token {s[:8]}... in a response: " + next(
            b for b in bodies if s in b)[:300]
    metrics = live.client.get("/metrics", headers=_auth(ADMIN)).text
    for s in SECRETS:
        assert s not in metrics
    # the database holds names, never tokens (WAL included)
    audit = live.client.get("/audit", params={"limit": 1000}, headers=_auth(ADMIN)).json()
    assert {a["who"] for a in audit} >= {"operator-test"}
    files = sorted(tmp_path.glob("pantilt.db*"))     # serve_factory's database, its -wal and -shm
    assert files, "no database file found to inspect"
    blob = b"".join(p.read_bytes() for p in files)
    for s in SECRETS:
        assert s.encode() not in blob, f"token {s[:8]}... stored in {files}"


def test_every_mutating_route_refuses_a_2mib_body(secured):
    live = secured
    before = _observable(live)
    big = b'{"name": "' + b"x" * (2 << 20) + b'"}'

    def chunks():
        for i in range(0, len(big), 64 << 10):
            yield big[i:i + (64 << 10)]
    with httpx.Client(base_url=live.url, timeout=30) as c:
        for method, path in sorted(set(_mutating(live.app))):
            url = _url(live, path)
            tok = HASHED if (method, path) in ADMIN_ONLY else OPERATOR
            hdrs = {**_auth(tok), "Content-Type": "application/json"}
            r = c.request(method, url, content=big, headers=hdrs)
            assert r.status_code == 413 and r.json()["error"] == "too_large", (method, path, r.status_code)
            r = c.request(method, url, content=chunks(), headers=hdrs)           # no Content-Length
            assert "content-length" not in r.request.headers
            assert r.status_code == 413, (method, path, "chunked", r.status_code, r.text[:200])
            r = c.request(method, url, content=big, headers={"Content-Type": "application/json"})
            assert r.status_code in (401, 413), (method, path, "no token", r.status_code)
        # the limit is on bodies, not on honest requests: a normal move still works afterwards
    assert _observable(live) == before
    r = live.client.post(f"/heads/{HEAD}/move", json={"pan_steps": 50}, headers=_auth(OPERATOR))
    assert r.status_code == 202


def test_cors_off_by_default_on_every_route(secured):
    live = secured
    with httpx.Client(base_url=live.url, timeout=15) as c:
        for method, path in sorted(set(_mutating(live.app))):
            url = _url(live, path)
            pre = c.options(url, headers={"Origin": "http://evil.example", "Access-Control-Request-Method": method,
                                          "Access-Control-Request-Headers": "authorization,content-type"})
            assert not any(k.startswith("access-control-") for k in pre.headers), (path, dict(pre.headers))
            assert pre.status_code != 500
    before = _observable(live)
    r = httpx.post(live.url + f"/api/v1/heads/{HEAD}/move", json={"pan_steps": -50},
                   headers={**_auth(OPERATOR), "Origin": "http://evil.example"})
    # a simple cross-origin request still reaches the API (CORS is not auth), but the browser gets no grant
    assert "access-control-allow-origin" not in r.headers
    assert r.status_code == 202 and before["true_steps"] == START


@pytest.mark.timeout(30)
@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "192.168.1.20", "10.0.0.1", "::ffff:127.0.0.1", "example.org"])
def test_no_tokens_refuses_any_non_loopback_host(host, tmp_path, capsys):
    from pantilt_service.cli import main
    from pantilt_service.config_file import config_from_mapping
    cfg = config_from_mapping({"server": {"host": "127.0.0.1", "port": 0, "database": str(tmp_path / "x.db")}})
    with pytest.raises(ConfigError, match="loopback"):
        cfg.check_exposure(host)
    if not host:
        return      # an empty --host means "not given" on the command line; the config check above is the one
    p = tmp_path / "c.toml"
    p.write_text(f'[server]\nhost = "127.0.0.1"\nport = 0\ndatabase = "{tmp_path / "y.db"}"\n')
    # --host on the command line overrides a loopback config: still refused, before anything listens
    t0 = time.monotonic()
    assert main(["serve", "--config", str(p), "--host", host]) == 1
    assert time.monotonic() - t0 < 10
    assert "loopback" in capsys.readouterr().err
    assert not (tmp_path / "y.db").exists(), "the service started (made its database) before refusing"


def test_loopback_hosts_allowed_without_tokens_and_any_host_with_tokens():
    from pantilt_service.config_file import config_from_mapping
    cfg = config_from_mapping({"server": {"host": "127.0.0.1", "port": 0}})
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        cfg.check_exposure(host)
    with_tokens = config_from_mapping({"server": {"host": "0.0.0.0", "port": 0},
                                       "tokens": [{"role": "admin", "token": "a-long-enough-admin-token-1"}]})
    with_tokens.check_exposure()
    with_tokens.check_exposure("::")


@pytest.mark.timeout(30)
def test_demo_refuses_a_non_loopback_host(tmp_path, capsys):
    from pantilt_service.cli import main
    t0 = time.monotonic()
    rc = main(["demo", "--host", "0.0.0.0", "--port", "0", "--database", str(tmp_path / "d.db")])
    assert rc == 1 and time.monotonic() - t0 < 15
    assert "loopback" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_schemathesis_with_tokens_positive_and_negative(secured, tmp_path):
    """``schemathesis run`` on the live URL with auth on: valid and invalid data, an admin token.

    Extends ``test_schemathesis.py`` (no tokens, valid data only): negative data
    reaches every validation path, whose 422s must match the documented schema,
    and ``ignored_auth`` replays requests without the token, which must be refused.
    """
    live = secured
    cfg = tmp_path / "schemathesis.toml"
    cfg.write_text(f'[parameters]\n"path.head_id" = "{HEAD}"\n')
    report = tmp_path / "st.ndjson"
    exe = Path(sys.executable).with_name("schemathesis")
    cmd = [str(exe), "--config-file", str(cfg), "run", live.url + "/api/v1/openapi.json",
           "-H", f"Authorization: Bearer {HASHED}",
           "--checks", "not_a_server_error,response_schema_conformance,ignored_auth",
           "--mode", "all", "-n", "5", "--seed", "1", "-w", "1", "--request-timeout", "15",
           "--phases", "examples,coverage,fuzzing", "--no-shrink",
           "--exclude-path", "/api/v1/events", "--exclude-path-regex", r"calibrations/\{run_id\}/events",
           "--exclude-path", "/api/v1/heads/{head_id}/calibrations",   # runs drive the head for long; test_runs.py
           "--exclude-path", "/api/v1/heads/{head_id}/stream.mjpeg",   # endless, as the events are; test_video.py
           "--report", "ndjson", "--report-ndjson-path", str(report), "--output-truncate", "true"]
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=110, cwd=tmp_path)
    took = time.monotonic() - t0
    codes = collections.Counter(int(c) for c in re.findall(r'"status_code":(\d+)', report.read_text()))
    tail = "\n".join(p.stdout.splitlines()[-60:])
    print(f"\nschemathesis {took:.1f} s, exit {p.returncode}; status codes seen: {dict(sorted(codes.items()))}")
    assert p.returncode == 0, tail + p.stderr[-2000:]
    assert "passed" in p.stdout and "Tested:" in p.stdout, tail
    assert not [c for c in codes if c >= 500], codes
    assert sum(v for c, v in codes.items() if c < 300) > 20, codes      # it reached the real head
    assert codes[401] > 0, codes                                          # ignored_auth really replayed
    for s in SECRETS:
        assert s not in p.stdout and s not in p.stderr
