"""Driver latency against the physical limit of the wire: ``python bench/driver_latency.py``.

For each protocol (FLIR PTU, Pelco-D, VISCA), the simulator serves the example rig over real TCP at
9600 baud (its link paces both directions at 10 bits a byte, as a UART), and
the driver (built by ``drivers.registry.open_unit``, as the service builds it)
reads the position:

- round trip of one ``position()`` call, median and 95th percentile;
- the time the same bytes alone take on the wire (request and reply bytes,
  counted from the driver's own frame log, x 10 bits / 9600 baud): the
  physical limit, since a unit answers only after the whole request arrived;
- their ratio (target: the driver adds under 20 %, ratio < 1.20);
- position queries per second that a busy port sustains with 4 threads
  hammering it, beside the wire's own maximum;
- one poll, ``motion()`` (the FLIR's four queries, targets then positions, go out in one write
  and the unit answers while the rest still arrive), median, beside its bytes' wire time: the
  poll may beat that sum, since a full-duplex line carries both directions at once;
- a halt while a poller runs: from ``halt()`` to the simulated unit telling its pan axis to stop,
  median and 90th percentile (it waits for at most the reply under way, and the unit executes it
  on arrival).

VISCA runs twice: serial VISCA over the paced TCP link like the others, and
VISCA over IP (``visca-udp://``, UDP on loopback with no UART behind it), whose
row has no wire time: it shows what the driver itself costs per exchange.

Runs in well under a minute; ``--quick`` for a smoke run.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import sys
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.registry import open_unit  # noqa: E402
from drivers.sim.rig import load_rig  # noqa: E402
from drivers.sim.simulator import Simulator  # noqa: E402
from drivers.unit import Limits  # noqa: E402

RIGS = {"flir-ptu": ROOT / "drivers/sim/rigs/ptu-d46.toml", "pelco-d": ROOT / "drivers/sim/rigs/pelco-d.toml",
        "visca": ROOT / "drivers/sim/rigs/visca.toml"}
# VISCA is also measured over IP (UDP, no UART): the wire time there is the datagrams' bytes on loopback,
# next to nothing, so its row shows the driver's own cost per exchange rather than a ratio to a UART
CASES = [("flir-ptu", "tcp"), ("pelco-d", "tcp"), ("visca", "tcp"), ("visca", "udp")]
TARGET_RATIO = 1.20


def _bytes_of(frames, since: float) -> int:
    return sum(len(f.data) for f in frames.recent() if f.time >= since)


def _halts_while_polling(unit, sim, n: int) -> list[float]:
    """Seconds from ``unit.halt()`` to the simulator's pan axis told to stop, ``n`` times, a poller running."""
    told: list[float] = []
    real = sim.head.pan.halt

    def halt():
        told.append(time.monotonic())
        return real()
    sim.head.pan.halt = halt
    stop = threading.Event()

    def poll():
        while not stop.is_set():
            unit.motion()
    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    out = []
    try:
        for i in range(n):
            time.sleep(0.02 + 0.06 * ((i * 7919) % 100) / 100)     # anywhere in a poll's round
            t0 = time.monotonic()
            unit.halt()
            at = next((t for t in told if t >= t0), None)
            if at is not None:
                out.append(at - t0)
    finally:
        stop.set()
        poller.join(5)
        sim.head.pan.halt = real
    return out


def measure(protocol: str, queries: int, busy_s: float, threads: int = 4, link: str = "tcp") -> dict:
    rig = load_rig(RIGS[protocol])
    baud = rig.head.baudrate
    with Simulator(rig) as sim:
        if link == "udp":
            host, port = sim.start_udp("127.0.0.1", 0)
            url = f"visca-udp://{host}:{port}"
        else:
            host, port = sim.start_tcp("127.0.0.1", 0)
            url = f"socket://{host}:{port}"
        options = {}
        if protocol in ("pelco-d", "visca"):
            options = {"limits": Limits(pan=tuple(rig.head.pan_limits), tilt=tuple(rig.head.tilt_limits))}
        unit = open_unit({"protocol": protocol, "port": url, "baudrate": baud,
                          "address": rig.head.address, "timeout": 1.0}, **options)
        unit.open()
        try:
            for _ in range(5):                   # warm up (imports, first allocations)
                unit.position()
            def timed(call):
                """(round trips, their bytes' wire times) of ``queries`` calls, s."""
                took, on_wire = [], []
                for _ in range(queries):
                    t_wall = time.time()
                    t0 = time.perf_counter()
                    call()
                    took.append(time.perf_counter() - t0)
                    on_wire.append(_bytes_of(unit.frames, t_wall) * 10 / baud if link != "udp" else float("nan"))
                return took, on_wire
            rtts, wire = timed(unit.position)
            polls, poll_wire = timed(unit.motion)
            # a busy port: several threads asking at once (the port serialises them)
            count = [0] * threads
            stop = threading.Event()

            def hammer(i):
                while not stop.is_set():
                    unit.position()
                    count[i] += 1

            workers = [threading.Thread(target=hammer, args=(i,)) for i in range(threads)]
            t0 = time.perf_counter()
            for w in workers:
                w.start()
            time.sleep(busy_s)
            stop.set()
            for w in workers:
                w.join(5)
            rate = sum(count) / (time.perf_counter() - t0)
            halts = _halts_while_polling(unit, sim, max(10, queries // 4))
            errors = unit.health().errors
        finally:
            unit.close()
    rtt_med = statistics.median(rtts)
    name = protocol if link == "tcp" else f"{protocol}/{link}"
    poll = {"poll_ms": statistics.median(polls) * 1e3, "poll_wire_ms": statistics.median(poll_wire) * 1e3,
            "halt_ms": statistics.median(halts) * 1e3, "halt_p90_ms": sorted(halts)[int(0.9 * (len(halts) - 1))] * 1e3}
    if link == "udp":
        return {"protocol": name, "baud": 0, "bytes": 0, "rtt_ms": rtt_med * 1e3,
                "rtt_p95_ms": sorted(rtts)[int(0.95 * (len(rtts) - 1))] * 1e3, "wire_ms": float("nan"),
                "ratio": float("nan"), "rate": rate, "wire_rate": float("nan"), "errors": errors, **poll}
    wire_med = statistics.median(wire)
    return {"protocol": name, "baud": baud, "bytes": round(wire_med * baud / 10), "rtt_ms": rtt_med * 1e3,
            "rtt_p95_ms": sorted(rtts)[int(0.95 * (len(rtts) - 1))] * 1e3, "wire_ms": wire_med * 1e3,
            "ratio": rtt_med / wire_med, "rate": rate, "wire_rate": 1.0 / wire_med, "errors": errors, **poll}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=150, help="timed position queries per protocol")
    ap.add_argument("--busy", type=float, default=4.0, help="seconds of the busy-port run per protocol")
    ap.add_argument("--quick", action="store_true", help="a short smoke run")
    args = ap.parse_args(argv)
    if args.quick:
        args.queries, args.busy = 20, 0.5
    rows = [measure(p, args.queries, args.busy, link=link) for p, link in CASES]
    print(f"driver latency: position() through the driver vs the bytes alone on the wire "
          f"({args.queries} queries; busy port: 4 threads for {args.busy:.1f} s)")
    head = (f"{'protocol':<10} {'baud':>5} {'bytes':>5} {'wire ms':>8} {'rtt ms':>8} {'p95 ms':>8} "
            f"{'ratio':>6} {'q/s':>7} {'wire q/s':>8} {'errors':>6} {'poll ms':>8} {'poll wire':>9} {'halt p50/p90':>13}")
    print(head)
    print("-" * len(head))
    ok = True
    for r in rows:
        print(f"{r['protocol']:<10} {r['baud']:>5} {r['bytes']:>5} {r['wire_ms']:>8.2f} {r['rtt_ms']:>8.2f} "
              f"{r['rtt_p95_ms']:>8.2f} {r['ratio']:>6.3f} {r['rate']:>7.1f} {r['wire_rate']:>8.1f} {r['errors']:>6} "
              f"{r['poll_ms']:>8.2f} {r['poll_wire_ms']:>9.2f} {r['halt_ms']:>6.1f}/{r['halt_p90_ms']:<6.1f}")
        ok &= r["ratio"] < TARGET_RATIO or r["baud"] == 0
    print(f"target: ratio < {TARGET_RATIO:.2f} (the driver adds under 20 % to the wire time): "
          f"{'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
