"""API load: the service on the simulator under concurrent readers and a stream of moves.

Reports requests/s and p50/p99 latency of ``GET /api/v1/heads/{id}`` with N
concurrent clients while another client sends moves, beside the same reads
against a bare FastAPI endpoint under the same uvicorn on the same machine
(the baseline ratio), and the time from a move request to the first byte of
the move on the serial line (the unit's FrameLog tx timestamp, read back via
``GET /heads/{id}/frames``). Both servers run in their own processes; the
load generator is asyncio + httpx in this one. Under a minute.

    .venv/bin/python bench/api_load.py [--clients 16] [--seconds 8] [--protocol flir-ptu]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

from _common import pct, started, stop_all

ROOT = Path(__file__).resolve().parents[1]

BARE = r'''
import sys, socket, uvicorn
from fastapi import FastAPI
app = FastAPI()
STATE = {"id": "ptu1", "connected": True, "move_status": "IDLE", "pan": {"steps": 0, "deg": 0.0},
         "tilt": {"steps": 0, "deg": 0.0}, "limits": {"pan_steps": [-3090, 3090], "tilt_steps": [-907, 604]}}
@app.get("/api/v1/heads/{head_id}")
def head(head_id: str):
    return STATE
s = socket.socket(); s.bind(("127.0.0.1", 0)); s.listen(128)
print(f"bare: http://127.0.0.1:{s.getsockname()[1]}/ ", flush=True)
uvicorn.Server(uvicorn.Config(app, log_level="info", access_log=True)).run(sockets=[s])  # as the service logs
'''


URL = r"(http://127\.0\.0\.1:\d+)/ "


async def load(url: str, head: str, clients: int, seconds: float, moves: bool) -> dict:
    lat: list[float] = []
    errors = 0
    move_lat: list[float] = []
    stop = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=clients + 2, max_keepalive_connections=clients + 2)
    async with httpx.AsyncClient(base_url=url + "/api/v1", timeout=10, limits=limits) as c:
        async def reader():
            nonlocal errors
            while time.monotonic() < stop:
                t0 = time.perf_counter()
                r = await c.get(f"/heads/{head}")
                lat.append(time.perf_counter() - t0)
                if r.status_code != 200:
                    errors += 1

        async def mover():
            nonlocal errors
            i = 0
            while time.monotonic() < stop:
                t0 = time.perf_counter()
                r = await c.post(f"/heads/{head}/move", json={"pan_steps": 400 if i % 2 else -400, "tilt_steps": 0})
                move_lat.append(time.perf_counter() - t0)
                if r.status_code != 202:
                    errors += 1
                i += 1
                await asyncio.sleep(0.2)
        t0 = time.perf_counter()
        await asyncio.gather(*[reader() for _ in range(clients)], *([mover()] if moves else []))
        wall = time.perf_counter() - t0
    return {"rps": len(lat) / wall, "p50_ms": 1e3 * pct(lat, 0.5), "p99_ms": 1e3 * pct(lat, 0.99),
            "n": len(lat), "errors": errors, "moves": len(move_lat),
            "move_p50_ms": 1e3 * pct(move_lat, 0.5) if move_lat else None}


MOVE_FRAME = re.compile(r"^(PP|TP)-?\d+")


def move_to_wire(url: str, head: str, n: int = 15) -> list[float]:
    """Seconds from sending POST /move to the first tx byte of that move on the serial line."""
    out = []
    with httpx.Client(base_url=url + "/api/v1", timeout=10) as c:
        for i in range(n):
            target = 150 + 10 * i if i % 2 else -150 - 10 * i
            time.sleep(0.4)   # idle between samples: what a single request sees
            t0 = time.time()
            r = c.post(f"/heads/{head}/move", json={"pan_steps": target})
            r.raise_for_status()
            frames = c.get(f"/heads/{head}/frames", params={"n": 50}).json()
            tx = [f for f in frames if f["dir"] == "tx" and f["time"] >= t0 and
                  (MOVE_FRAME.match(f["text"]) or f["text"].startswith(f"PP{target}") or
                   (f["hex"].startswith("ff") and len(f["hex"].split()) == 7 and f["hex"].split()[3] == "4b"))]
            if tx:
                out.append(tx[0]["time"] - t0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--protocol", default="flir-ptu", choices=["flir-ptu", "pelco-d"])
    args = ap.parse_args(argv)
    head = "ptu1" if args.protocol == "flir-ptu" else "pelco1"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as tmp:
        svc, url = started([sys.executable, "-m", "pantilt_service.cli", "demo", "--port", "0", "--protocol",
                            args.protocol, "--database", str(Path(tmp) / "bench.db")], URL, env=env, cwd=tmp,
                           timeout=30)
        bare, bare_url = started([sys.executable, "-c", BARE], URL, env=env, timeout=30)
        try:
            end = time.monotonic() + 15
            while not httpx.get(f"{url}/api/v1/heads/{head}").json()["connected"]:
                if time.monotonic() > end:
                    raise RuntimeError("the head never connected")
                time.sleep(0.1)
            wire = move_to_wire(url, head)
            asyncio.run(load(url, head, 4, 1.0, False))        # warm-up
            s = asyncio.run(load(url, head, args.clients, args.seconds, True))
            b = asyncio.run(load(bare_url, head, args.clients, args.seconds, False))
        finally:
            stop_all(svc, bare)
    print(f"api_load: {args.clients} concurrent readers of GET /heads/{head} for {args.seconds:g} s "
          f"({args.protocol} simulator, moves at 5 Hz alongside)")
    print(f"  service : {s['rps']:8.0f} req/s  p50 {s['p50_ms']:6.2f} ms  p99 {s['p99_ms']:6.2f} ms  "
          f"({s['n']} reads, {s['moves']} moves, move p50 {s['move_p50_ms']:.2f} ms, {s['errors']} errors)")
    print(f"  bare    : {b['rps']:8.0f} req/s  p50 {b['p50_ms']:6.2f} ms  p99 {b['p99_ms']:6.2f} ms  "
          f"({b['n']} reads, {b['errors']} errors)")
    print(f"  ratio   : service/bare throughput {s['rps'] / b['rps']:.2f}, p50 latency x{s['p50_ms'] / b['p50_ms']:.2f}")
    if wire:
        print(f"  move request -> first byte on the serial line: median {1e3 * statistics.median(wire):.2f} ms, "
              f"max {1e3 * max(wire):.2f} ms over {len(wire)} moves")
    else:
        print("  move request -> first byte: no move frame found in the frame log")
    return 1 if s["errors"] or b["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
