"""Fleet over MQTT: 6 ``pantilt serve`` processes, one Mosquitto, one ``pantilt fleet`` front.

Runs the same measurements at 6 heads (one per host), 24 (four per host) and 96 (sixteen per host),
all on light simulated FLIR PTUs (protocol-exact simulators without a camera: no renderer is ever
made, so one process holds them all), and prints them side by side, then each beside the first
size's figure (the ratio):

- a move through the fleet front (REST -> MQTT -> host) to its first byte on the serial line
  (the host's frame log), beside the same move through the host's own REST (the baseline):
  median and p90, and the difference of the medians;
- a state change seen at the host (its state's time) to the fleet front's event stream, p50/p99,
  beside the same change on the host's own event stream;
- the broker's CPU (user + system, /proc) per head, with the heads idle and with every head
  moving (a move a second each, state published at the poll rate);
- the fleet front's own CPU (idle / every head moving, % of one core) and memory (resident, at the
  end of the run);
- where the machine's CPU goes meanwhile: the hosts' (every ``pantilt serve`` together) and the
  simulated units' (the one process that holds them), idle and busy, so a latency that grows with the
  heads is laid at the part that grew.

    .venv/bin/python bench/fleet.py [--hosts 6] [--heads 6 24 96] [--samples 24]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

from _common import pct, started, stop_all

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RIG = ROOT / "drivers" / "sim" / "rigs" / "ptu-d46.toml"
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

SIM_FARM = r'''
import json, sys
from drivers.sim.simulator import Simulator
sims = [Simulator(sys.argv[2]) for _ in range(int(sys.argv[1]))]
print(json.dumps([f"socket://%s:%d" % s.start_tcp("127.0.0.1", 0) for s in sims]), flush=True)
sys.stdin.read()
'''


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def iso_s(t: str) -> float:
    return dt.datetime.fromisoformat(t.replace("Z", "+00:00")).timestamp()


class Stream:
    """An SSE stream read in a thread: (arrival, event) of every state event."""

    def __init__(self, url: str):
        self.events: list[tuple[float, dict]] = []
        self._stop = False
        self.t = threading.Thread(target=self._run, args=(url,), daemon=True)
        self.t.start()

    def _run(self, url):
        with httpx.stream("GET", url, timeout=None) as r:
            for line in r.iter_lines():
                if self._stop:
                    return
                if line.startswith("data: "):
                    now = time.time()
                    ev = json.loads(line[6:])
                    if ev.get("type") == "state":
                        self.events.append((now, ev))

    def close(self):
        self._stop = True


def first_tx(client: httpx.Client, head: str, t0: float, target: int) -> float | None:
    frames = client.get(f"/heads/{head}/frames", params={"n": 60}).json()
    tx = [f for f in frames if f["dir"] == "tx" and f["time"] >= t0 and f["text"].startswith(f"PP{target}")]
    return tx[0]["time"] - t0 if tx else None


def run(n_hosts: int, per_host: int, samples: int, tmp: Path) -> dict:
    from pantilt_service.mqtt.broker import Account, Mosquitto
    sites = [f"site{i + 1}" for i in range(n_hosts)]
    accounts = [Account(s, f"{s}-password-0123", "service", s) for s in sites] + \
        [Account("fleet", "fleet-password-0123", "fleet")]
    broker = Mosquitto(tmp / f"broker-{per_host}", accounts).start()
    procs = []
    try:
        farm, urls = started([sys.executable, "-c", SIM_FARM, str(n_hosts * per_host), str(RIG)], r"^(\[.*\])$",
                             env=ENV, stdin=subprocess.PIPE)
        procs.append(farm)
        urls = json.loads(urls)
        from drivers.sim.rig import load_rig
        baud = load_rig(RIG).head.baudrate
        hosts = {}
        for i, site in enumerate(sites):
            heads = "".join(f'''
[[heads]]
id = "ptu{j + 1}"
protocol = "flir-ptu"
port = "{urls[i * per_host + j]}"
baudrate = {baud}
timeout = 0.5
''' for j in range(per_host))
            cfg = tmp / f"{site}-{per_host}.toml"
            cfg.write_text(f'''[server]
host = "127.0.0.1"
port = 0
database = "{tmp / f"{site}-{per_host}.db"}"
log_level = "warning"
{heads}
[mqtt]
url = "{broker.url}"
site = "{site}"
username = "{site}"
password = "{site}-password-0123"
keepalive_s = 10
''')
            p, url = started([sys.executable, "-m", "pantilt_service.cli", "serve", "--config", str(cfg)],
                             r"(http://127\.0\.0\.1:\d+)/ ", env=ENV)
            procs.append(p)
            hosts[site] = url
        fp, fleet = started([sys.executable, "-m", "pantilt_service.cli", "fleet", "--mqtt",
                             f"mqtt://fleet@127.0.0.1:{broker.port}", "--port", "0"],
                            r"(http://127\.0\.0\.1:\d+)/ ", env=dict(ENV, PANTILT_MQTT_PASSWORD="fleet-password-0123"))
        procs.append(fp)
        n = n_hosts * per_host
        fc = httpx.Client(base_url=fleet + "/api/v1", timeout=15)
        # one kept-alive client per host, as for the fleet (a new httpx client costs tens of ms)
        hc = {s: httpx.Client(base_url=u + "/api/v1", timeout=15) for s, u in hosts.items()}
        end = time.monotonic() + 60
        while True:
            heads = fc.get("/heads").json()
            if len(heads) == n and all(h["connected"] and h["available"] for h in heads):
                break
            if time.monotonic() > end:
                raise RuntimeError(f"only {len(heads)} of {n} heads at the fleet")
            time.sleep(0.3)

        for site, c in hc.items():   # warm-up: each path's first request sets up its connection
            c.get("/heads/ptu1")
            fc.get(f"/heads/{site}:ptu1")
        # 1. command -> first serial byte, fleet vs the host's own REST, alternating, idle between samples
        via_fleet, via_host = [], []
        pairs = [(s, f"ptu{j + 1}") for j in range(per_host) for s in sites]
        for i in range(samples):
            site, head = pairs[i % len(pairs)]
            for kind in (("fleet", "host") if i % 2 else ("host", "fleet")):
                target = (150 + 10 * i) * (1 if kind == "fleet" else -1)
                time.sleep(0.35)
                t0 = time.time()
                if kind == "fleet":
                    r = fc.post(f"/heads/{site}:{head}/move", json={"pan_steps": target})
                else:
                    r = hc[site].post(f"/heads/{head}/move", json={"pan_steps": target})
                r.raise_for_status()
                d = first_tx(hc[site], head, t0, target)
                if d is not None:
                    (via_fleet if kind == "fleet" else via_host).append(d)

        # 2. state change at the host -> the fleet's event stream, beside the host's own stream
        fleet_stream = Stream(fleet + "/api/v1/events")
        host_streams = {s: Stream(u + "/api/v1/events") for s, u in hosts.items()}
        time.sleep(1.0)
        t_start = time.time()
        moves = 0
        for k in range(3):
            for site, head in pairs:
                hc[site].post(f"/heads/{head}/move", json={"pan_steps": 300 if k % 2 else -300})
                moves += 1
            time.sleep(2.5)
        fleet_stream.close()
        for s in host_streams.values():
            s.close()
        lat_fleet = [a - iso_s(ev["state"]["time"]) for a, ev in fleet_stream.events
                     if iso_s(ev["state"]["time"]) >= t_start and ev["state"].get("time")]
        lat_host = [a - iso_s(ev["time"]) for st in host_streams.values() for a, ev in st.events
                    if iso_s(ev["time"]) >= t_start]

        # 3. broker CPU per head: idle, then every head moving
        host_pids = [p.pid for p in procs[1:-1]]

        def hosts_cpu() -> float:
            return sum(cpu_seconds(pid) for pid in host_pids)
        time.sleep(2.0)
        c0, f0, h0, s0, w0 = broker.cpu_seconds(), cpu_seconds(fp.pid), hosts_cpu(), cpu_seconds(farm.pid), \
            time.monotonic()
        time.sleep(8.0)
        took = time.monotonic() - w0
        idle_cpu = (broker.cpu_seconds() - c0) / took
        front_idle = (cpu_seconds(fp.pid) - f0) / took
        hosts_idle, farm_idle = (hosts_cpu() - h0) / took, (cpu_seconds(farm.pid) - s0) / took
        stop = time.monotonic() + 8.0
        c0, f0, h0, s0, w0 = broker.cpu_seconds(), cpu_seconds(fp.pid), hosts_cpu(), cpu_seconds(farm.pid), \
            time.monotonic()
        k = sent = 0
        while time.monotonic() < stop:
            round_start = time.monotonic()
            for site, head in pairs:
                hc[site].post(f"/heads/{head}/move", json={"pan_steps": 400 if k % 2 else -400})
                sent += 1
            k += 1
            time.sleep(max(0.0, 1.0 - (time.monotonic() - round_start)))
        took = time.monotonic() - w0
        busy_cpu = (broker.cpu_seconds() - c0) / took
        front_busy = (cpu_seconds(fp.pid) - f0) / took
        hosts_busy, farm_busy = (hosts_cpu() - h0) / took, (cpu_seconds(farm.pid) - s0) / took
        return {"heads": n, "hosts": n_hosts, "fleet_ms": [1e3 * x for x in via_fleet],
                "host_ms": [1e3 * x for x in via_host], "state_fleet_ms": [1e3 * x for x in lat_fleet],
                "state_host_ms": [1e3 * x for x in lat_host], "idle_cpu": idle_cpu, "busy_cpu": busy_cpu,
                "moves": moves, "busy_moves_s": sent / took, "front_idle_cpu": front_idle,
                "front_busy_cpu": front_busy, "front_rss_mb": rss_mb(fp.pid), "load": os.getloadavg()[0],
                "hosts_idle_cpu": hosts_idle, "hosts_busy_cpu": hosts_busy, "farm_idle_cpu": farm_idle,
                "farm_busy_cpu": farm_busy}
    finally:
        stop_all(*procs)
        broker.stop()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hosts", type=int, default=6)
    ap.add_argument("--heads", type=int, nargs="+", default=[6, 24, 96],
                    help="total heads per run (multiples of --hosts)")
    ap.add_argument("--samples", type=int, default=24, help="moves per path for the first-byte figure")
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.heads:
            results.append(run(args.hosts, max(1, n // args.hosts), args.samples, Path(tmp)))
            r = results[-1]   # as each size ends: a long run interrupted keeps what it measured
            print(f"  ({r['heads']} heads: fleet first byte median {statistics.median(r['fleet_ms']):.2f} ms, "
                  f"load average {r['load']:.1f})", flush=True)
    print(f"fleet: {args.hosts} pantilt serve processes + one Mosquitto + one pantilt fleet, light simulated FLIR "
          f"PTUs (no camera), {os.cpu_count()} CPUs")
    print(f"  {'heads':>5} | {'move->first byte: fleet':>24} {'host REST':>18} {'diff':>8} | "
          f"{'state->front: fleet p50/p99':>28} {'host SSE p50/p99':>18} | {'broker CPU idle / busy':>22} | "
          f"{'front CPU idle / busy, RSS':>27}")
    for r in results:
        f, h = r["fleet_ms"], r["host_ms"]
        sf, sh = r["state_fleet_ms"], r["state_host_ms"]
        diff = statistics.median(f) - statistics.median(h)
        print(f"  {r['heads']:>5} | {statistics.median(f):7.2f} ms (p90 {pct(f, .9):6.2f}) "
              f"{statistics.median(h):7.2f} (p90 {pct(h, .9):6.2f}) {diff:+7.2f} | "
              f"{pct(sf, .5):8.2f} / {pct(sf, .99):7.2f} ms ({len(sf):4d}) {pct(sh, .5):7.2f} / {pct(sh, .99):6.2f} | "
              f"{100 * r['idle_cpu']:8.2f}% / {100 * r['busy_cpu']:6.2f}% | "
              f"{100 * r['front_idle_cpu']:6.2f}% / {100 * r['front_busy_cpu']:6.2f}%, {r['front_rss_mb']:5.0f} MB")
    print(f"  {'heads':>5} | {'where the CPU goes, idle / busy:':31} {'hosts':>17} {'simulated units':>17}"
          f" {'front + broker':>17}   {'the machine':>11}")
    for r in results:
        parts = [(r["hosts_idle_cpu"], r["hosts_busy_cpu"]), (r["farm_idle_cpu"], r["farm_busy_cpu"]),
                 (r["front_idle_cpu"] + r["idle_cpu"], r["front_busy_cpu"] + r["busy_cpu"])]
        cells = " ".join(f"{100 * i:7.1f}% / {100 * b:6.1f}%" for i, b in parts)
        share = sum(b for _, b in parts) / (os.cpu_count() or 1)
        print(f"  {r['heads']:>5} | {'':31} {cells}   {100 * share:5.1f}% busy")
    print("  (CPU: % of one core; busy: every head sent a move each second, as sent: "
          + ", ".join(f"{r['busy_moves_s']:.0f}/s at {r['heads']}" for r in results) + "; the machine's load average "
          "at each size's end: " + ", ".join(f"{r['load']:.1f}" for r in results) + ")")
    if len(results) > 1:
        a = results[0]
        print(f"  beside {a['heads']} heads (x):")
        for b in results[1:]:
            ratio = b["heads"] / a["heads"]
            print(f"  {b['heads']:>5} | x{ratio:.0f} heads: fleet first byte median x"
                  f"{statistics.median(b['fleet_ms']) / statistics.median(a['fleet_ms']):.2f} "
                  f"(p90 x{pct(b['fleet_ms'], .9) / pct(a['fleet_ms'], .9):.2f}), host REST x"
                  f"{statistics.median(b['host_ms']) / statistics.median(a['host_ms']):.2f}; state p50 x"
                  f"{pct(b['state_fleet_ms'], .5) / pct(a['state_fleet_ms'], .5):.2f}, p99 x"
                  f"{pct(b['state_fleet_ms'], .99) / pct(a['state_fleet_ms'], .99):.2f}; broker CPU busy x"
                  f"{b['busy_cpu'] / max(a['busy_cpu'], 1e-9):.2f}; front CPU busy x"
                  f"{b['front_busy_cpu'] / max(a['front_busy_cpu'], 1e-9):.2f}, RSS x"
                  f"{b['front_rss_mb'] / a['front_rss_mb']:.2f}")
    within = all(statistics.median(r["fleet_ms"]) <= 1.5 * statistics.median(results[0]["fleet_ms"])
                 for r in results)
    print(f"  target: fleet first-byte median within 1.5x of the {results[0]['heads']}-head figure at every size: "
          f"{'met' if within else 'NOT met'}")
    ok = all(statistics.median(r["fleet_ms"]) - statistics.median(r["host_ms"]) <= 10 for r in results)
    print(f"  target: fleet median within 10 ms of the host's own REST: {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
