"""Credentials in URLs: only where a browser can't send a header, as one-use tickets, never in a log.

Real app under uvicorn with tokens, real simulator (with camera) over TCP, real SQLite file.
"""

from __future__ import annotations

import json
import logging
import re
import time

import httpx
import pytest

HEAD = "ptu1"
VIEWER, OPERATOR, ADMIN = "url-viewer-tok-4c1d9e", "url-operator-tok-7a2b55", "url-admin-tok-e03f18"
# where a browser opens a URL without headers: EventSource, <img>, WebSocket
URL_ROUTES = {("GET", "/api/v1/events"), ("GET", "/api/v1/calibrations/{run_id}/events"),
              ("GET", "/api/v1/heads/{head_id}/snapshot"), ("GET", "/api/v1/heads/{head_id}/stream.mjpeg"),
              ("GET", "/api/v1/calibrations/{run_id}/stations/{index}/image")}
PARAMS = {"head_id": HEAD, "name": "door", "run_id": "r-1", "index": "0", "cal_id": "c-1"}


def _auth(tok):
    return {"Authorization": f"Bearer {tok}"}


@pytest.fixture
def secured(sim_factory, serve_factory, config_factory):
    sim = sim_factory("flir-ptu", camera=True)
    live = serve_factory(config_factory([sim], tokens={VIEWER: "viewer", OPERATOR: "operator", ADMIN: "admin"}),
                         log_level="info")
    live.sim = sim
    live.wait_connected(HEAD)
    return live


def _ticket(live, tok, kind=None) -> str:
    r = httpx.post(live.url + "/api/v1/tickets", headers=_auth(tok), timeout=10,
                   **({} if kind is None else {"json": {"kind": kind}}))
    assert r.status_code == 201, r.text
    return r.json()["ticket"]


def _url(path):
    return re.sub(r"\{(\w+)\}", lambda m: PARAMS[m.group(1)], path)


@pytest.mark.timeout(90)
def test_a_token_in_the_url_is_refused_on_every_route_that_takes_a_header(secured):
    """Admin routes included: the token is valid, yet the URL is where it must not be (401 saying why)."""
    routes = [(m.upper(), p) for p, ops in secured.app.openapi()["paths"].items() for m in ops]
    others = sorted(set(routes) - URL_ROUTES - {("GET", "/api/v1/healthz")})
    assert len(others) >= 25
    with httpx.Client(base_url=secured.url, timeout=10) as c:
        for method, path in others:
            for params in ({"token": ADMIN}, {"%74oken": ADMIN}, {"Token": ADMIN}, {"ticket": _ticket(secured, ADMIN)}):
                # a hand-built query: httpx would encode the '%' of '%74oken'
                query = "&".join(f"{k}={v}" for k, v in params.items())
                r = c.request(method, f"{_url(path)}?{query}", json={}, headers={})
                assert r.status_code == 401, (method, path, params.keys(), r.status_code, r.text[:200])
                body = r.json()
                assert body["error"] == "unauthorized" and "URL" in body["detail"] and "Bearer" in body["detail"]
                assert ADMIN not in r.text
            if method == "GET":   # the same token in the header works (or fails for reasons of its own)
                r = c.get(_url(path), headers=_auth(ADMIN))
                assert r.status_code != 401, (method, path, r.text)
    assert secured.sim.true_steps() == (0, 0)   # nothing refused moved the head


@pytest.mark.timeout(60)
def test_url_routes_take_a_token_or_a_one_use_ticket_of_the_tokens_role(secured):
    live = secured
    c = httpx.Client(base_url=live.url + "/api/v1", timeout=15)
    snap = f"/heads/{HEAD}/snapshot"
    assert c.get(snap, params={"token": VIEWER}).status_code == 200          # older clients
    assert c.get(f"{snap}?%74oken={VIEWER}").status_code == 200              # the same name, encoded
    t = _ticket(live, VIEWER, "snapshot")
    r = c.get(snap, params={"ticket": t})
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    r = c.get(snap, params={"ticket": t})                                    # spent
    assert r.status_code == 401 and "used or expired" in r.json()["detail"], r.text
    assert c.get(snap, params={"ticket": "made-up-ticket"}).status_code == 401
    t = _ticket(live, VIEWER)
    with c.stream("GET", "/events", params={"ticket": t}) as resp:
        assert resp.status_code == 200
        assert next(resp.iter_lines()).startswith(": connected")
    # a ticket carries its token's role: a viewer's ticket can't drive the jog socket, an operator's can
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect
    ws_url = live.url.replace("http", "ws") + f"/api/v1/heads/{HEAD}/jog"
    with connect(ws_url + "?ticket=" + _ticket(live, VIEWER, "jog")) as ws:
        with pytest.raises(ConnectionClosed) as e:
            ws.send(json.dumps({"pan": 0.5}))
            ws.recv(3)
    assert e.value.rcvd.code == 4403
    with connect(ws_url + "?ticket=" + _ticket(live, OPERATOR, "jog")) as ws:
        ws.send(json.dumps({"pan": 0.0, "tilt": 0.0}))
        assert json.loads(ws.recv(3))["type"] == "ok"
    # a ticket is asked for with the header; the tickets route itself takes no URL credential
    r = c.post("/tickets", params={"token": VIEWER})
    assert r.status_code == 401 and "URL" in r.json()["detail"]
    r = c.post("/tickets", params={"ticket": _ticket(live, ADMIN)})
    assert r.status_code == 401
    r = c.post("/tickets", headers=_auth(OPERATOR))
    assert r.json()["role"] == "operator" and 0 < r.json()["expires_in_s"] <= 120
    # two credentials in one URL: refused, not guessed between
    r = c.get(snap, params=[("ticket", _ticket(live, VIEWER, "snapshot")), ("token", VIEWER)])
    assert r.status_code == 401
    c.close()


@pytest.mark.timeout(30)
def test_a_ticket_expires(secured):
    live = secured
    live.app.state.auth.tickets.ttl_s = 0.3
    t = _ticket(live, VIEWER, "snapshot")
    time.sleep(0.5)
    r = httpx.get(live.url + f"/api/v1/heads/{HEAD}/snapshot", params={"ticket": t}, timeout=10)
    assert r.status_code == 401 and "expired" in r.json()["detail"]


@pytest.mark.timeout(30)
def test_an_unknown_heads_404_lists_the_heads_only_to_a_valid_token(secured):
    with httpx.Client(base_url=secured.url + "/api/v1", timeout=10) as c:
        for path in ("/heads/nope", "/heads/nope/presets", "/heads/nope/snapshot"):
            for headers in ({}, _auth("not-a-token")):
                r = c.get(path, headers=headers)
                assert r.status_code == 401 and HEAD not in r.text, (path, r.status_code, r.text)
            r = c.post("/heads/nope/move", json={"pan_steps": 1})
            assert r.status_code == 401 and HEAD not in r.text, r.text
            r = c.get(path, headers=_auth(VIEWER))
            assert r.status_code == 404 and HEAD in r.json()["detail"], r.text   # a valid token may know


class _Grab(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record):
        if record.name.startswith(("httpx", "httpcore")):
            return
        self.lines.append(f"{record.name}: {self.format(record)}")


@pytest.mark.timeout(60)
def test_tokens_and_tickets_are_redacted_in_every_log_however_the_name_is_spelled(secured):
    live = secured
    grab = _Grab()
    grab.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger()
    for n in ("", "uvicorn.access", "uvicorn.error"):   # uvicorn's loggers don't propagate to the root
        logging.getLogger(n).addHandler(grab)
    level = root.level
    root.setLevel(logging.DEBUG)
    secrets = {}
    try:
        with httpx.Client(base_url=live.url, timeout=10) as c:
            for i, name in enumerate(["%74oken", "TOKEN", "tok%65n", "%54%4F%4B%45%4E", "token", "ticket", "Ticket"]):
                secret = f"leaked-secret-{i}-x9"
                secrets[name] = secret
                c.get(f"/api/v1/heads/{HEAD}/snapshot?a=1&{name}={secret}&b=2")
                c.get(f"/api/v1/heads/{HEAD}?{name}={secret}")
            # repeated: every value goes, not only the first or the last
            c.get(f"/api/v1/heads/{HEAD}?token=leaked-rep-1&token=leaked-rep-2&x=token")
            secrets["rep1"], secrets["rep2"] = "leaked-rep-1", "leaked-rep-2"
        # not only uvicorn's loggers: a child of ours and somebody else's
        logging.getLogger("pantilt.heads").warning("link to %s", f"http://cam/snap?token={ADMIN}")
        logging.getLogger("some.library").info("GET /x?Token=%s", OPERATOR)
        logging.getLogger("pantilt.api").info('jog message {"pan": 1, "token": "%s"}', VIEWER)
        try:
            raise RuntimeError(f"failed at http://h/p?ticket={ADMIN}")
        except RuntimeError:
            logging.getLogger("pantilt.app").exception("with a traceback")
        time.sleep(0.3)
    finally:
        for n in ("", "uvicorn.access", "uvicorn.error"):
            logging.getLogger(n).removeHandler(grab)
        root.setLevel(level)
    text = "\n".join(grab.lines)
    assert f"/api/v1/heads/{HEAD}/snapshot?a=1&" in text, "the access log was not captured, so this could not fail"
    for name, secret in secrets.items():
        assert secret not in text, (name, next(line for line in grab.lines if secret in line))
    for secret in (ADMIN, OPERATOR, VIEWER):
        assert secret not in text, next(line for line in grab.lines if secret in line)
    assert "&b=2" in text and "with a traceback" in text and "RuntimeError" in text   # the rest stays readable
