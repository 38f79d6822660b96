"""Access control: every endpoint refuses missing, wrong and under-privileged tokens; tokens never logged."""

from __future__ import annotations

import hashlib
import json
import logging
import re

import httpx
import pytest

from calibration.errors import ConfigError

HEAD = "pelco1"
VIEWER, OPERATOR, ADMIN, HASHED = ("viewer-token-0123456789", "operator-token-0123456789",
                                   "admin-token-0123456789abc", "hashed-admin-token-98765")
ADMIN_ONLY = {("POST", "/api/v1/heads/{head_id}/calibrations"), ("PUT", "/api/v1/heads/{head_id}/calibration"),
              ("POST", "/api/v1/calibrations/{run_id}/cancel"), ("GET", "/api/v1/audit"),
              ("PUT", "/api/v1/heads/{head_id}/schedules"), ("POST", "/api/v1/heads/{head_id}/schedules/{index}/run"),
              ("POST", "/api/v1/registrations")}
OPEN = {("GET", "/api/v1/healthz")}
# these change nothing: a viewer needs tickets for its event streams, and may triangulate and draw rays
VIEWER_MAY = {("POST", "/api/v1/tickets"), ("POST", "/api/v1/targets/triangulate"), ("POST", "/api/v1/targets/ray")}
PARAMS = {"head_id": HEAD, "name": "door", "run_id": "r-1", "index": "0", "cal_id": "c-1"}


@pytest.fixture
def secured(sim_factory, serve_factory, config_factory):
    from pantilt_service.config import TokenConfig
    sim = sim_factory("pelco-d", camera=False)
    cfg = config_factory([sim], tokens={VIEWER: "viewer", OPERATOR: "operator", ADMIN: "admin"})
    cfg.tokens.append(TokenConfig(role="admin", token_sha256=hashlib.sha256(HASHED.encode()).hexdigest(),
                                  name="hashed-admin"))
    live = serve_factory(cfg, log_level="info")
    live.sim = sim
    live.wait_connected(HEAD)
    return live


def _routes(app):
    for path, ops in app.openapi()["paths"].items():
        for method in ops:
            yield method.upper(), path


def _url(path):
    return re.sub(r"\{(\w+)\}", lambda m: PARAMS[m.group(1)], path)


def test_every_endpoint_refuses_missing_wrong_and_weak_tokens(secured):
    routes = sorted(set(_routes(secured.app)))
    assert len(routes) >= 25
    with httpx.Client(base_url=secured.url, timeout=10) as c:
        for method, path in routes:
            if (method, path) in OPEN:
                continue
            url = _url(path)
            r = c.request(method, url, json={})
            assert r.status_code == 401, (method, path, r.status_code)
            assert r.json()["error"] == "unauthorized" and "Bearer" in r.headers.get_list("www-authenticate")
            r = c.request(method, url, json={}, headers={"Authorization": "Bearer not-a-real-token-at-all"})
            assert r.status_code == 401 and "not-a-real" not in r.text, (method, path)
            r = c.request(method, url, json={}, headers={"Authorization": "Basic dXNlcjpwYXNz"})
            assert r.status_code == 401, (method, path)
            mutating = method != "GET"
            needs = ("admin" if (method, path) in ADMIN_ONLY else
                     "operator" if mutating and (method, path) not in VIEWER_MAY else "viewer")
            weak = {"admin": [VIEWER, OPERATOR], "operator": [VIEWER], "viewer": []}[needs]
            for tok in weak:
                r = c.request(method, url, json={}, headers={"Authorization": f"Bearer {tok}"})
                assert r.status_code == 403, (method, path, tok[:6], r.status_code)
                assert r.json()["error"] == "forbidden" and needs in r.json()["detail"], (method, path, r.json())
                assert tok not in r.text
    assert secured.sim.true_steps() == (0, 0)      # nothing refused moved the head


def test_good_tokens_work_and_roles(secured):
    with httpx.Client(base_url=secured.url + "/api/v1", timeout=10) as c:
        for tok, role in ((VIEWER, "viewer"), (OPERATOR, "operator"), (ADMIN, "admin"), (HASHED, "admin")):
            r = c.get("/whoami", headers={"Authorization": f"Bearer {tok}"})
            assert r.json()["role"] == role and r.json()["auth_required"] is True
        assert c.get(f"/heads/{HEAD}", headers={"Authorization": f"Bearer {VIEWER}"}).status_code == 200
        r = c.get(f"/heads/{HEAD}", params={"token": VIEWER})    # ?token= only where a header can't go
        assert r.status_code == 401 and "URL" in r.json()["detail"], r.text
        r = c.post(f"/heads/{HEAD}/move", json={"pan_steps": 50}, headers={"Authorization": f"Bearer {OPERATOR}"})
        assert r.status_code == 202
        audit = c.get("/audit", headers={"Authorization": f"Bearer {HASHED}"}).json()
        assert audit[0]["who"] == "operator-test" and audit[0]["action"] == "move"
        with c.stream("GET", "/events", params={"token": VIEWER}) as resp:
            assert resp.status_code == 200
        assert httpx.get(secured.url + "/healthz").status_code == 200    # probes need no token


def test_tokens_never_logged(secured):
    lines = []

    class Grab(logging.Handler):
        def emit(self, record):
            lines.append(self.format(record))
    h = Grab()
    loggers = [logging.getLogger(n) for n in ("uvicorn.access", "uvicorn.error", "pantilt", "")]
    for lg in loggers:
        lg.addHandler(h)
    try:
        with httpx.Client(base_url=secured.url + "/api/v1", timeout=10) as c:
            c.get(f"/heads/{HEAD}", params={"token": OPERATOR})
            c.get(f"/heads/{HEAD}", params={"token": "wrong-token-secret-xyz"})
            c.get(f"/heads/{HEAD}", headers={"Authorization": f"Bearer {ADMIN}"})
            c.get(f"/heads/{HEAD}", params={"x": "1", "token": ADMIN, "y": "2"})
    finally:
        for lg in loggers:
            lg.removeHandler(h)
    text = "\n".join(lines)
    assert "GET /api/v1/heads/pelco1" in text          # the access log is on, so this could fail
    for secret in (OPERATOR, ADMIN, "wrong-token-secret-xyz"):
        assert secret not in text
    assert "token=***" in text


def test_jog_needs_an_operator_token(secured):
    from websockets.sync.client import connect
    from websockets.exceptions import ConnectionClosed
    base = secured.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
    for url, first, code in ((base, {"pan": 1}, 4401), (base + f"?token={VIEWER}", {"pan": 1}, 4403),
                             (base, {"pan": 1, "token": "bogus-token-bogus"}, 4401)):
        with connect(url) as ws:
            try:
                ws.send(json.dumps(first))
                ws.recv(3)
                raise AssertionError("not closed")
            except ConnectionClosed as e:
                assert e.rcvd.code == code
    assert secured.sim.true_steps() == (0, 0)
    with connect(base) as ws:
        ws.send(json.dumps({"pan": 0.5, "speed": 0.2, "token": OPERATOR}))
        assert json.loads(ws.recv(3))["type"] == "ok"


def test_cors_off_unless_configured(sim_factory, serve_factory, config_factory, tmp_path):
    sim = sim_factory("pelco-d", camera=False)
    off = serve_factory(config_factory([sim]), db=tmp_path / "a.db")
    pre = {"Origin": "http://evil.example", "Access-Control-Request-Method": "POST"}
    r = httpx.options(off.url + f"/api/v1/heads/{HEAD}/move", headers=pre)
    assert "access-control-allow-origin" not in r.headers
    r = httpx.get(off.url + "/api/v1/heads", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in r.headers
    on = serve_factory(config_factory([sim], cors_origins=["http://ok.example"]), db=tmp_path / "b.db")
    r = httpx.options(on.url + f"/api/v1/heads/{HEAD}/move",
                      headers={**pre, "Origin": "http://ok.example"})
    assert r.headers.get("access-control-allow-origin") == "http://ok.example"
    r = httpx.get(on.url + "/api/v1/heads", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in r.headers


def test_no_tokens_means_loopback_only(tmp_path, capsys):
    from pantilt_service.cli import main
    from pantilt_service.commands.serve import serve
    from pantilt_service.config_file import config_from_mapping
    cfg = config_from_mapping({"server": {"host": "0.0.0.0", "port": 0, "database": str(tmp_path / "x.db")}})
    with pytest.raises(ConfigError, match="loopback"):
        serve(cfg)
    p = tmp_path / "c.toml"
    p.write_text('[server]\nhost = "0.0.0.0"\nport = 0\n')
    assert main(["serve", "--config", str(p)]) == 1
    assert "loopback" in capsys.readouterr().err
