"""Load on loopback: many readers and writers at once, on two heads (FLIR PTU and Pelco-D simulators).

16 reader threads poll ``GET /heads/{id}`` (and the list), 2 writers per head
send absolute moves one after another, each with its own operator token, for
a bounded time. Checked:

- no errors: every read 200, every move 202 (superseded ones say so);
- per-head command order: what the simulated unit received (its axis targets,
  recorded on the simulator side) contains each writer's accepted moves in the
  order that writer sent them; a move answered "superseded" never reached the
  unit; the head ends at the last move on the wire, and the service says so;
- the audit log names each writer (its token's name) for each accepted move;
- latency p50/p99 of reads and moves, printed (and a generous p99 bound).
"""

from __future__ import annotations

import collections
import statistics
import threading
import time

import httpx
import pytest

FAST = {"max_speed": 20000, "acceleration": 80000}
READERS, WRITERS_PER_HEAD, DURATION_S = 16, 2, 8.0
HEADS = {"ptu1": "flir-ptu", "pelco1": "pelco-d"}
TOKENS = {"viewer-load-token-000000": "viewer", "operator-load-token-0000a": "operator",
          "operator-load-token-0000b": "operator", "admin-load-token-0000000": "admin"}


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))] if xs else float("nan")


class Recorder:
    """Every pan target the simulated unit was given, in order (the unit's side of the wire)."""

    def __init__(self, axis):
        self.targets: list[int] = []
        self._orig = axis.move_to
        self._lock = threading.Lock()

        def move_to(target):
            with self._lock:
                self.targets.append(round(float(target)))
            return self._orig(target)
        axis.move_to = move_to

    def distinct(self) -> list[int]:
        """Consecutive repeats removed (a resent or re-applied target is the same command)."""
        out: list[int] = []
        for t in self.targets:
            if not out or out[-1] != t:
                out.append(t)
        return out


def _is_subsequence(sub, seq) -> bool:
    it = iter(seq)
    return all(any(x == y for y in it) for x in sub)


@pytest.mark.timeout(90)
def test_concurrent_readers_and_writers(sim_factory, serve_factory, config_factory):
    sims = {hid: sim_factory(proto, camera=False, **FAST) for hid, proto in HEADS.items()}
    cfg = config_factory(list(sims.values()), tokens=TOKENS, ids=list(sims))
    for i, t in enumerate(cfg.tokens):       # each writer's own name in the audit log
        if t.role == "operator":
            t.name = f"writer-{i}"
    writer_tokens = [(t.token, t.name) for t in cfg.tokens if t.role == "operator"]
    viewer = next(t.token for t in cfg.tokens if t.role == "viewer")
    admin = next(t.token for t in cfg.tokens if t.role == "admin")
    live = serve_factory(cfg)
    for hid in sims:
        live.wait_connected(hid, 15)
    recorders = {hid: Recorder(s.sim.head.pan) for hid, s in sims.items()}
    limits = {hid: live.service.worker(hid).limits for hid in sims}

    stop = threading.Event()
    lock = threading.Lock()
    read_lat: list[float] = []
    move_lat: list[float] = []
    errors: list = []
    shown_down: list = []      # a poll that timed out on a loaded machine shows the head down for a moment
    codes: collections.Counter = collections.Counter()
    sent: dict[tuple[str, int], list[tuple[int, bool]]] = collections.defaultdict(list)   # (head, writer) -> [(pan, superseded)]

    def reader(i: int):
        hid = list(sims)[i % len(sims)]
        with httpx.Client(base_url=live.url + "/api/v1", timeout=20,
                          headers={"Authorization": f"Bearer {viewer}"}) as c:
            n = 0
            while not stop.is_set():
                t0 = time.perf_counter()
                try:
                    r = c.get("/heads" if n % 8 == 7 else f"/heads/{hid}")
                except httpx.HTTPError as e:
                    with lock:
                        errors.append(f"read: {type(e).__name__}: {e}")
                    continue
                dt = time.perf_counter() - t0
                n += 1
                with lock:
                    codes[("GET", r.status_code)] += 1
                    read_lat.append(dt)
                    if r.status_code != 200:
                        errors.append(("read", r.status_code, r.text[:200]))
                    elif n % 8 != 0 and r.json().get("connected") is False:
                        shown_down.append(r.text[:200])

    def writer(hid: str, w: int):
        token, _ = writer_tokens[w]
        (plo, phi) = limits[hid].pan
        span = min(phi, -plo) // 2
        with httpx.Client(base_url=live.url + "/api/v1", timeout=20,
                          headers={"Authorization": f"Bearer {token}"}) as c:
            seq = 0
            while not stop.is_set():
                # unique per (writer, seq): the unit's log tells whose move it was and which one
                pan = (-1 if w else 1) * (100 + (seq * 7) % span)
                seq += 1
                t0 = time.perf_counter()
                try:
                    r = c.post(f"/heads/{hid}/move", json={"pan_steps": pan, "tilt_steps": 0})
                except httpx.HTTPError as e:
                    with lock:
                        errors.append(f"move: {type(e).__name__}: {e}")
                    continue
                dt = time.perf_counter() - t0
                with lock:
                    codes[("POST", r.status_code)] += 1
                    move_lat.append(dt)
                    if r.status_code != 202:
                        errors.append(("move", r.status_code, r.text[:200]))
                        continue
                    sent[(hid, w)].append((pan, bool(r.json().get("superseded"))))
                time.sleep(0.02)

    threads = [threading.Thread(target=reader, args=(i,), daemon=True) for i in range(READERS)]
    threads += [threading.Thread(target=writer, args=(hid, w), daemon=True)
                for hid in sims for w in range(WRITERS_PER_HEAD)]
    t_start = time.monotonic()
    for t in threads:
        t.start()
    time.sleep(DURATION_S)
    stop.set()
    for t in threads:
        t.join(30)
    elapsed = time.monotonic() - t_start
    assert not any(t.is_alive() for t in threads), "a client hung"

    n_reads, n_moves = len(read_lat), len(move_lat)
    print(f"\nload: {elapsed:.1f} s, {READERS} readers, {WRITERS_PER_HEAD * len(sims)} writers on {len(sims)} heads")
    print(f"  reads {n_reads} ({n_reads / elapsed:.0f}/s): p50 {1000 * statistics.median(read_lat):.1f} ms, "
          f"p99 {1000 * _pct(read_lat, 0.99):.1f} ms")
    print(f"  moves {n_moves} ({n_moves / elapsed:.0f}/s): p50 {1000 * statistics.median(move_lat):.1f} ms, "
          f"p99 {1000 * _pct(move_lat, 0.99):.1f} ms")
    print(f"  codes {dict(codes)}; superseded {sum(s for v in sent.values() for _, s in v)}")
    print(f"  reads showing the head disconnected: {len(shown_down)}")
    assert not errors, errors[:5]
    assert len(shown_down) <= n_reads // 100, shown_down[:3]
    assert n_reads > 200 and n_moves > 40, (n_reads, n_moves)

    for hid, sim in sims.items():
        assert sim.sim.head.wait_idle(15)
        wire = recorders[hid].distinct()
        for w in range(WRITERS_PER_HEAD):
            moves = sent[(hid, w)]
            accepted = [p for p, sup in moves if not sup]
            superseded = {p for p, sup in moves if sup}
            assert len(accepted) > 5, (hid, w, moves[:10])
            assert _is_subsequence(accepted, wire), \
                f"{hid} writer {w}: its moves reached the unit out of order (sent {accepted[:20]}, wire {wire[:40]})"
            stray = superseded & set(wire) - set(accepted)
            assert not stray, f"{hid} writer {w}: moves answered 'superseded' reached the unit: {sorted(stray)[:10]}"
        true_pan = round(sim.true_steps()[0])
        assert true_pan == wire[-1], (hid, true_pan, wire[-5:])
        live.wait_idle(hid)
        j = live.client.get(f"/heads/{hid}", headers={"Authorization": f"Bearer {viewer}"}).json()
        assert j["pan"]["steps"] == true_pan and j["move_status"] == "IDLE", j

    audit = live.client.get("/audit", params={"limit": 1000}, headers={"Authorization": f"Bearer {admin}"}).json()
    by_who = collections.Counter((a["who"], a["head"]) for a in audit if a["action"] == "move")
    for hid in sims:
        for w, (_, name) in enumerate(writer_tokens):
            n_sent = len(sent[(hid, w)])
            # the newest 1000 entries cover this test's moves unless there were more than that
            assert by_who[(name, hid)] == n_sent or sum(by_who.values()) == 1000, (name, hid, by_who, n_sent)
    for tok, _ in writer_tokens:
        assert tok not in str(audit)
    # a generous bound, so a service that blocks reads behind the serial line fails here
    assert _pct(read_lat, 0.99) < 2.0, _pct(read_lat, 0.99)
