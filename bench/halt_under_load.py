"""Halt under load: how fast POST /halt answers, and the head stops, while clients flood the service.

The simulated FLIR head runs in this process (its serial line on a loopback TCP port, its camera on
another), so the moment the unit is told to stop is read off the simulator itself; the service runs
as ``pantilt serve`` in its own process (the guarded HTTP protocol, the access log to a file), and
each flood runs in a process of its own, so neither competes with the measurement for a GIL.

Each phase starts a flood, waits for it to ramp up, then repeats: a velocity move, and once the
head is moving a halt on a fresh connection, timing request -> response, request -> the unit's
halt (the simulator's axis told to stop) and request -> head at rest. Phases: idle (the baseline),
snapshots, state reads, event streams, jog sockets, half-open connections, and all of them at once.
Each is printed beside the idle figure (ratio); the target is within 2x idle and under 100 ms to
respond. Loopback only, bounded in clients and time (about a minute), stops by itself; exits 1
only when a halt was refused or no trial could be made.

    .venv/bin/python bench/halt_under_load.py [--trials 8] [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import multiprocessing as mp
import os
import re
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import stop_all

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

HEAD = "ptu1"
# clients per flood (each flood its own process); bounded so that a 2-core machine finishes in a minute
FLOODS = {
    "snapshots": 40,       # GET /heads/ptu1/snapshot back to back
    "state reads": 40,     # GET /heads/ptu1 back to back
    "event streams": 100,  # open GET /events streams, read as they come
    "jog sockets": 20,     # jog WebSockets sending a zero vector every 100 ms
    "half-open": 1000,     # connections that never send a request, reopened as they are closed
}
MAX_OPENS_PER_S = 1000     # the half-open flood's reconnect rate, bounded
TARGET_RATIO, TARGET_MS = 2.0, 100.0


# -- floods (each in its own process) -------------------------------------------------------------

def flood(kind: str, n: int, base: str, seconds: float, ready) -> None:
    asyncio.run(_flood(kind, n, base, seconds, ready))


async def _flood(kind: str, n: int, base: str, seconds: float, ready) -> None:
    import httpx
    stop = time.monotonic() + seconds
    if kind == "half-open":
        return await _half_open(n, base, stop, ready)
    if kind == "jog sockets":
        import websockets
        url = base.replace("http://", "ws://") + f"/api/v1/heads/{HEAD}/jog"

        async def jogger():
            async with websockets.connect(url, open_timeout=20) as ws:
                while time.monotonic() < stop:
                    await ws.send('{"pan": 0.0, "tilt": 0.0}')
                    await ws.recv()
                    await asyncio.sleep(0.1)
        tasks = [asyncio.create_task(jogger()) for _ in range(n)]
        ready.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        return
    limits = httpx.Limits(max_connections=n + 2, max_keepalive_connections=n + 2)
    async with httpx.AsyncClient(base_url=base + "/api/v1", timeout=30, limits=limits) as c:
        if kind == "event streams":
            async def stream():
                async with c.stream("GET", "/events") as r:
                    async for _ in r.aiter_lines():
                        if time.monotonic() > stop:
                            return
        else:
            path = f"/heads/{HEAD}/snapshot" if kind == "snapshots" else f"/heads/{HEAD}"

            async def stream():
                while time.monotonic() < stop:
                    try:
                        r = await c.get(path)
                        await r.aread()
                    except httpx.HTTPError:
                        await asyncio.sleep(0.05)
        tasks = [asyncio.create_task(stream()) for _ in range(n)]
        ready.set()
        await asyncio.wait(tasks, timeout=max(0.0, stop - time.monotonic()) + 1)
        for t in tasks:
            t.cancel()


async def _half_open(n: int, base: str, stop: float, ready) -> None:
    host, port = base.removeprefix("http://").rsplit(":", 1)
    socks: dict[int, socket.socket] = {}
    poller = select.poll()   # (select() stops at descriptor 1024)
    budget_t, budget = time.monotonic(), 0

    def top_up():
        nonlocal budget_t, budget
        now = time.monotonic()
        if now - budget_t >= 1.0:
            budget_t, budget = now, 0
        while len(socks) < n and budget < MAX_OPENS_PER_S:
            s = socket.socket()
            s.setblocking(False)
            s.connect_ex((host, int(port)))
            socks[s.fileno()] = s
            poller.register(s, select.POLLIN)
            budget += 1
    top_up()
    ready.set()
    while time.monotonic() < stop:
        await asyncio.sleep(0.05)
        for fd, _ in poller.poll(0):   # closed by the service: an idle connection's only event
            poller.unregister(fd)
            socks.pop(fd).close()
        top_up()
    for s in socks.values():
        s.close()


# -- the head and the service -----------------------------------------------------------------------

class Halts:
    """Monotonic times at which the simulator's pan axis was told to stop."""

    def __init__(self, axis):
        self.times: list[float] = []
        real = axis.halt

        def halt():
            self.times.append(time.monotonic())
            return real()
        axis.halt = halt

    def after(self, t: float) -> float | None:
        return next((x for x in self.times if x >= t), None)


def start_service(sim_url: str, camera: str, rig, tmp: Path) -> tuple[subprocess.Popen, str]:
    b = rig.board
    (tmp / "pantilt.toml").write_text(f"""
[server]
host = "127.0.0.1"
port = 0
database = "{tmp / 'bench.db'}"
log_level = "info"

[[heads]]
id = "{HEAD}"
protocol = "{rig.head.protocol}"
port = "{sim_url}"
baudrate = {rig.head.baudrate}
camera = "{camera}"

[heads.board]
type = "{b.type}"
squares = [{b.squares[0]}, {b.squares[1]}]
square_length = {b.square_length}
marker_length = {b.marker_length}
dictionary = "{b.dictionary}"
""")
    out = open(tmp / "service.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "pantilt_service.cli", "serve", "--config", str(tmp / "pantilt.toml")],
                            stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    end = time.monotonic() + 30
    while time.monotonic() < end:
        m = re.search(r"(http://127\.0\.0\.1:\d+)/ ", (tmp / "service.log").read_text())
        if m:
            return proc, m.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("the service did not start:\n" + (tmp / "service.log").read_text()[-2000:])


def request(port: int, method: str, path: str, body: dict | None = None, timeout: float = 30) -> tuple[int, float]:
    """(status, seconds) of one request on a fresh connection."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    data = json.dumps(body).encode() if body is not None else None
    t0 = time.perf_counter()
    conn.request(method, path, body=data, headers={"Content-Type": "application/json"} if data else {})
    r = conn.getresponse()
    r.read()
    took = time.perf_counter() - t0
    conn.close()
    return r.status, took


def trial(port: int, sim, halts: Halts, sign: int) -> dict | None:
    """One velocity move, then a halt once the head moves: the three times, or None (never moved)."""
    status, _ = request(port, "POST", f"/api/v1/heads/{HEAD}/velocity",
                        {"pan_deg_s": 20.0 * sign, "tilt_deg_s": 0.0, "timeout_s": 3.0})
    if status != 202:
        return None
    end = time.monotonic() + 10
    while not sim.head.moving():
        if time.monotonic() > end:
            return None
        time.sleep(0.002)
    time.sleep(0.15)
    t0 = time.monotonic()
    status, took = request(port, "POST", f"/api/v1/heads/{HEAD}/halt")
    if status != 200:
        return {"status": status, "respond": took, "unit": None, "rest": None}
    end = time.monotonic() + 5
    while sim.head.moving() and time.monotonic() < end:
        time.sleep(0.005)
    now = time.monotonic()
    rest = now - sim.head.idle_for(now)
    told = halts.after(t0)
    return {"status": status, "respond": took, "unit": None if told is None else told - t0,
            "rest": max(0.0, rest - t0) if not sim.head.moving() else None}


def phase(name: str, kinds: list[str], port: int, base: str, sim, halts: Halts, trials: int) -> list[dict]:
    ctx = mp.get_context("spawn")
    procs, readies = [], []
    for kind in kinds:
        ready = ctx.Event()
        p = ctx.Process(target=flood, args=(kind, FLOODS[kind], base, 60.0, ready), daemon=True)
        p.start()
        procs.append(p)
        readies.append(ready)
    try:
        for r in readies:
            r.wait(30)
        time.sleep(1.5 if kinds else 0.2)   # let the flood ramp up
        out = []
        for i in range(trials):
            t = trial(port, sim, halts, 1 if i % 2 == 0 else -1)
            if t is not None:
                out.append(t)
            time.sleep(0.2)
        return out
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.join(10)
        request(port, "POST", f"/api/v1/heads/{HEAD}/halt")


def summary(results: list[dict], key: str) -> tuple[float, float] | None:
    vals = [r[key] for r in results if r.get(key) is not None]
    return (statistics.median(vals) * 1e3, max(vals) * 1e3) if vals else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=8, help="halts per phase (default %(default)s)")
    ap.add_argument("--quick", action="store_true", help="idle, snapshots and half-open only")
    args = ap.parse_args(argv)

    from drivers.sim.rig import load_rig
    from drivers.sim.simulator import Simulator
    rig = load_rig(ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml")
    sim = Simulator(rig)
    halts = Halts(sim.head.pan)
    phases = [("idle", [])] + [(k, [k]) for k in FLOODS] + [("all at once", list(FLOODS))]
    if args.quick:
        phases = [p for p in phases if p[0] in ("idle", "snapshots", "half-open")]
    with tempfile.TemporaryDirectory() as tmp:
        shost, sport = sim.start_tcp("127.0.0.1", 0)
        chost, cport = sim.start_camera("127.0.0.1", 0)
        svc, base = start_service(f"socket://{shost}:{sport}", f"http://{chost}:{cport}/snapshot.png", rig, Path(tmp))
        port = int(base.rsplit(":", 1)[1])
        rows = []
        try:
            end = time.monotonic() + 20
            while True:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
                conn.request("GET", f"/api/v1/heads/{HEAD}")
                if json.loads(conn.getresponse().read()).get("connected"):
                    break
                if time.monotonic() > end:
                    raise RuntimeError("the head never connected")
                time.sleep(0.2)
            phase("warm-up", [], port, base, sim, halts, 2)
            for name, kinds in phases:
                t0 = time.monotonic()
                res = phase(name, kinds, port, base, sim, halts, args.trials)
                rows.append((name, res, time.monotonic() - t0))
        finally:
            stop_all(svc)
            sim.close()

    idle = {k: summary(rows[0][1], k) for k in ("respond", "unit", "rest")}
    print(f"halt_under_load: {rig.head.protocol} simulator on loopback, pantilt serve in its own process, "
          f"{args.trials} halts per phase (fresh connection each), floods: "
          + ", ".join(f"{k} {v}" for k, v in FLOODS.items()))
    print(f"  {'phase':<14} {'respond p50/max ms':>19} {'x idle':>7}   {'to unit p50/max':>16} {'x idle':>7}   "
          f"{'to rest p50/max':>16}   target")
    worst, broken = True, False
    for name, res, took in rows:
        cells, ok = [], True
        for key in ("respond", "unit", "rest"):
            s, base_s = summary(res, key), idle[key]
            if s is None:
                cells.append(f"{'-':>16}" + ("" if key == "rest" else f" {'-':>7}"))
                ok = False
                continue
            ratio = s[0] / base_s[0] if base_s and base_s[0] > 0 else float("nan")
            cells.append(f"{s[0]:7.1f} / {s[1]:7.1f}" + ("" if key == "rest" else f" {ratio:6.2f}x"))
            if key == "respond":
                ok = ok and s[1] < TARGET_MS and (name == "idle" or ratio <= TARGET_RATIO)
        failed = sum(1 for r in res if r["status"] != 200)
        lost = args.trials - len(res)
        note = ("ok" if ok else "MISSED") + (f" ({failed} halts not 200)" if failed else "") + \
               (f" ({lost} trials never moved)" if lost else "")
        worst = worst and ok
        broken = broken or bool(failed) or not res
        print(f"  {name:<14} {cells[0]:>27}   {cells[1]:>24}   {cells[2]:>16}   {note}   [{took:.0f} s]")
    print(f"  target: halt answered within {TARGET_RATIO:g}x the idle median and under {TARGET_MS:g} ms (max) under "
          f"every flood: {'met' if worst else 'NOT met'}")
    # the wire's own limit: the halt frame and its reply at the line's rate (10 bits a byte); request ->
    # unit at idle is that plus HTTP, the worker and at most one poll query already on the wire
    wire_ms = 1000.0 * 10 * (len(b"H ") + len(b"* \r\n")) / rig.head.baudrate
    if idle["unit"]:
        print(f"  halt frame + reply on the wire at {rig.head.baudrate} baud: {wire_ms:.1f} ms; request -> unit at "
              f"idle {idle['unit'][0]:.1f} ms = {idle['unit'][0] / wire_ms:.1f}x the wire (target 3x)")
    return 1 if broken else 0   # a missed target is a figure to report; a halt refused is a failure


if __name__ == "__main__":
    sys.exit(main())
