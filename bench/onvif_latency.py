"""ONVIF against REST on the same running service: ``python bench/onvif_latency.py``.

`pantilt serve` runs in its own process with ``[onvif]`` and one user (so every SOAP request
carries a WS-UsernameToken digest that is verified, as an NVR's does), on the example FLIR rig
simulated over TCP at 9600 baud. In one run, alternating sample by sample:

- ContinuousMove (ONVIF) beside ``POST /heads/{id}/velocity`` (REST): from sending the request to
  the first byte of the velocity command (``PS``/``TS``/``CV``) on the serial line;
- Stop (ONVIF) beside ``POST /heads/{id}/halt`` (REST): to the first byte of ``H``.
  Serial-line times are the unit's own frame log (``GET /heads/{id}/frames``, tx timestamps).
- Requests per second of SOAP GetStatus (each with a fresh digest) beside REST ``GET /heads/{id}``
  (with a bearer token), N concurrent clients each.

Prints medians and the ONVIF/REST ratios. Target: ONVIF within 1.5x of REST's median latency.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import httpx

from _common import drain, stop_all

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.sim.rig import load_rig  # noqa: E402
from drivers.sim.simulator import Simulator  # noqa: E402
from pantilt_service.onvif.wsse import password_digest  # noqa: E402

HEAD, USER, PASSWORD, TOKEN = "ptu1", "nvr", "bench-password", "bench-operator-token-0123456789"
TARGET = 1.5
VELOCITY = re.compile(r"^(PS|TS)-?\d+$|^CV$")


def config(tmp: Path, serial_url: str) -> Path:
    p = tmp / "bench.toml"
    p.write_text(f'''
[server]
port = 0
database = "{tmp / 'bench.db'}"
log_level = "warning"

[[heads]]
id = "{HEAD}"
protocol = "flir-ptu"
port = "{serial_url}"

[[tokens]]
token = "{TOKEN}"
role = "operator"

[onvif]
port = 0
discovery = false

[[onvif.users]]
username = "{USER}"
password = "{PASSWORD}"
role = "operator"
''')
    return p


def start_service(cfg: Path):
    proc = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "serve", "--config", str(cfg)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    rest = onvif = None
    end = time.monotonic() + 60
    while time.monotonic() < end and not (rest and onvif):
        line = proc.stdout.readline()
        if not line:
            break
        if m := re.search(r"pantilt: (http://127\.0\.0\.1:\d+)/  \(API", line):
            rest = m.group(1)
        if m := re.search(r"ONVIF device (http://127\.0\.0\.1:\d+)/onvif/device_service", line):
            onvif = m.group(1)
    if not (rest and onvif):
        proc.kill()
        raise RuntimeError("pantilt serve did not start")
    drain(proc)
    return proc, rest, onvif


def soap(body: str) -> bytes:
    nonce = os.urandom(16)
    created = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    return ('<s:Envelope xmlns:s="http://www.w3.org/2003/05/soap-envelope" '
            'xmlns:tt="http://www.onvif.org/ver10/schema" xmlns:tptz="http://www.onvif.org/ver20/ptz/wsdl">'
            '<s:Header><wsse:Security xmlns:wsse="http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-'
            'secext-1.0.xsd" xmlns:wsu="http://docs.oasis-open.org/wss/2004/01/oasis-200401-wss-wssecurity-utility-'
            f'1.0.xsd"><wsse:UsernameToken><wsse:Username>{USER}</wsse:Username><wsse:Password Type="http://docs.'
            'oasis-open.org/wss/2004/01/oasis-200401-wss-username-token-profile-1.0#PasswordDigest">'
            f'{password_digest(nonce, created, PASSWORD)}</wsse:Password><wsse:Nonce>{base64.b64encode(nonce).decode()}'
            f'</wsse:Nonce><wsu:Created>{created}</wsu:Created></wsse:UsernameToken></wsse:Security></s:Header>'
            f'<s:Body>{body}</s:Body></s:Envelope>').encode()


def continuous(x: float) -> bytes:
    return soap(f'<tptz:ContinuousMove><tptz:ProfileToken>{HEAD}</tptz:ProfileToken><tptz:Velocity>'
                f'<tt:PanTilt x="{x}" y="0"/></tptz:Velocity><tptz:Timeout>PT2S</tptz:Timeout></tptz:ContinuousMove>')


def stop() -> bytes:
    return soap(f"<tptz:Stop><tptz:ProfileToken>{HEAD}</tptz:ProfileToken><tptz:PanTilt>true</tptz:PanTilt>"
                "</tptz:Stop>")


def first_tx(rest: httpx.Client, since: float, match) -> float | None:
    frames = rest.get(f"/heads/{HEAD}/frames", params={"n": 200}).json()
    tx = [f["time"] for f in frames if f["dir"] == "tx" and f["time"] >= since and match(f["text"].strip())]
    return min(tx) - since if tx else None


def latencies(rest_url: str, onvif_url: str, n: int) -> dict[str, list[float]]:
    out = {k: [] for k in ("onvif_move", "rest_move", "onvif_stop", "rest_stop")}
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=rest_url + "/api/v1", headers=auth, timeout=10) as rest, \
            httpx.Client(timeout=10, headers={"Content-Type": "application/soap+xml"}) as ov:
        ptz = onvif_url + "/onvif/ptz_service"
        for i in range(n):
            speed = 0.25 if i % 2 else -0.25
            for door in (("onvif", "rest") if i % 2 else ("rest", "onvif")):   # alternate who goes first
                time.sleep(0.25)          # idle between samples: what a single request sees
                body = continuous(speed)  # (the digest is made before the clock starts, as an NVR's is)
                t0 = time.time()
                if door == "onvif":
                    r = ov.post(ptz, content=body)
                else:
                    r = rest.post(f"/heads/{HEAD}/velocity", json={"pan_deg_s": 40 * speed, "timeout_s": 2.0})
                assert r.status_code in (200, 202), r.text
                time.sleep(0.15)
                dt = first_tx(rest, t0, VELOCITY.match)
                if dt is not None:
                    out[f"{door}_move"].append(dt)
                body = stop()
                t0 = time.time()
                r = ov.post(ptz, content=body) if door == "onvif" else rest.post(f"/heads/{HEAD}/halt")
                assert r.status_code == 200, r.text
                dt = first_tx(rest, t0, lambda t: t == "H")
                if dt is not None:
                    out[f"{door}_stop"].append(dt)
    return out


async def throughput(rest_url: str, onvif_url: str, clients: int, seconds: float) -> dict[str, float]:
    async def run(make_request) -> float:
        count = 0
        end = time.monotonic() + seconds
        limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
        async with httpx.AsyncClient(timeout=10, limits=limits) as c:
            async def worker():
                nonlocal count
                while time.monotonic() < end:
                    r = await make_request(c)
                    assert r.status_code == 200, r.text[:200]
                    count += 1
            t0 = time.perf_counter()
            await asyncio.gather(*(worker() for _ in range(clients)))
            return count / (time.perf_counter() - t0)

    status = f"<tptz:GetStatus><tptz:ProfileToken>{HEAD}</tptz:ProfileToken></tptz:GetStatus>"
    out = {}
    for _ in range(2):   # twice each, interleaved; the better of the two (the machine is shared)
        out["onvif"] = max(out.get("onvif", 0), await run(lambda c: c.post(
            onvif_url + "/onvif/ptz_service", content=soap(status), headers={"Content-Type": "application/soap+xml"})))
        out["rest"] = max(out.get("rest", 0), await run(lambda c: c.get(
            f"{rest_url}/api/v1/heads/{HEAD}", headers={"Authorization": f"Bearer {TOKEN}"})))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20, help="latency samples per door and command")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=4.0)
    args = ap.parse_args(argv)
    rig = load_rig(ROOT / "drivers/sim/rigs/ptu-d46.toml")
    with Simulator(rig) as sim, tempfile.TemporaryDirectory() as tmp:
        h, p = sim.start_tcp("127.0.0.1", 0)
        proc, rest_url, onvif_url = start_service(config(Path(tmp), f"socket://{h}:{p}"))
        try:
            end = time.monotonic() + 20
            while not httpx.get(f"{rest_url}/api/v1/heads/{HEAD}", headers={"Authorization": f"Bearer {TOKEN}"}
                                ).json().get("connected"):
                if time.monotonic() > end:
                    raise RuntimeError("the head never connected")
                time.sleep(0.1)
            lat = latencies(rest_url, onvif_url, args.samples)
            rps = asyncio.run(throughput(rest_url, onvif_url, args.clients, args.seconds))
        finally:
            stop_all(proc)

    def med(k):
        return 1e3 * statistics.median(lat[k]) if lat[k] else float("nan")

    print(f"onvif_latency: request -> first byte on the serial line (flir-ptu simulator, 9600 baud), "
          f"{args.samples} samples each, median (max)")
    worst = 0.0
    for cmd, what in (("move", "ContinuousMove vs POST /velocity"), ("stop", "Stop vs POST /halt")):
        o, r = med(f"onvif_{cmd}"), med(f"rest_{cmd}")
        worst = max(worst, o / r)
        print(f"  {what:34s} ONVIF {o:6.2f} ms ({1e3 * max(lat[f'onvif_{cmd}']):6.2f})   "
              f"REST {r:6.2f} ms ({1e3 * max(lat[f'rest_{cmd}']):6.2f})   ratio {o / r:.2f} "
              f"[{len(lat[f'onvif_{cmd}'])}/{len(lat[f'rest_{cmd}'])} found]")
    print(f"  requests/s with {args.clients} clients for {args.seconds:g} s: SOAP GetStatus (digest checked) "
          f"{rps['onvif']:.0f}/s, REST GET /heads/{HEAD} (bearer) {rps['rest']:.0f}/s, "
          f"ratio {rps['onvif'] / rps['rest']:.2f}")
    print(f"  target: ONVIF median within {TARGET}x of REST's: {'met' if worst <= TARGET else 'NOT met'} "
          f"(worst ratio {worst:.2f})")
    return 0 if worst <= TARGET else 1


if __name__ == "__main__":
    sys.exit(main())
