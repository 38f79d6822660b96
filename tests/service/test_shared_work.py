"""Work done once for every client, not once per client: what keeps a flood of readers off a halt's path.

Issue 17: with 100 event streams open while a head moves (17 state events a second), the service
serialised every event once per stream and woke its event loop once per stream, and each of 40
clients polling a head's state had its answer validated and serialised afresh; all of it on the
event loop a halt's request has to pass through.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time

import httpx
import pytest

HEAD = "pelco1"


@pytest.fixture
def live(sim_factory, serve_factory, config_factory):
    sim = sim_factory("pelco-d", camera=False)
    live = serve_factory(config_factory([sim]))
    live.wait_connected(HEAD)
    return live


class CountingJson:
    """Stands in for the ``json`` module of the events route: counts what it serialises."""

    def __init__(self):
        self.dumped = []

    def dumps(self, obj, **kw):
        self.dumped.append(obj)
        return json.dumps(obj, **kw)

    def __getattr__(self, name):
        return getattr(json, name)


@pytest.mark.timeout(60)
def test_each_event_is_serialised_once_for_every_stream(live, monkeypatch):
    from pantilt_service.edge import sse as route   # where the SSE bytes are made (the edge, since issue 20)
    streams, probes = 6, 20
    counting = CountingJson()
    monkeypatch.setattr(route, "json", counting)
    got = [[] for _ in range(streams)]
    opened = [threading.Event() for _ in range(streams)]
    bus = live.service.bus

    def read(i):
        with httpx.Client(base_url=live.url + "/api/v1", timeout=15) as c:
            with c.stream("GET", "/events", params={"head": HEAD}) as r:
                assert r.status_code == 200
                for line in r.iter_lines():
                    opened[i].set()   # (subscribed before the stream's first line)
                    if line.startswith("data: "):
                        ev = json.loads(line[6:])
                        if ev["type"] == "probe":
                            got[i].append(ev["n"])
                            if ev["n"] == probes - 1:
                                return
    threads = [threading.Thread(target=read, args=(i,), daemon=True) for i in range(streams)]
    for t in threads:
        t.start()
    assert all(o.wait(10) for o in opened), "the streams did not open"
    for n in range(probes):
        bus.publish({"type": "probe", "head": HEAD, "n": n})
    for t in threads:
        t.join(15)
    assert got == [list(range(probes))] * streams            # every stream got every event, in order
    probed = [d for d in counting.dumped if isinstance(d, dict) and d.get("type") == "probe"]
    assert sorted(d["n"] for d in probed) == list(range(probes)), \
        f"{len(probed)} serialisations of {probes} events for {streams} streams"


def test_the_bus_wakes_each_event_loop_once_per_event_however_many_subscribe():
    from pantilt_service.core.events import EventBus
    bus = EventBus()
    loop = asyncio.new_event_loop()
    wakes = []
    real = loop.call_soon_threadsafe

    def counted(*a, **kw):
        wakes.append(a)
        return real(*a, **kw)
    loop.call_soon_threadsafe = counted
    subs = []

    async def subscribe(n):
        subs.extend(bus.subscribe() for _ in range(n))
    loop.run_until_complete(subscribe(50))
    for n in range(10):   # from this thread, as a head's worker publishes from its own
        bus.publish({"type": "probe", "n": n})

    async def drain():
        return [[(await s.get(1.0))["n"] for _ in range(10)] for s in subs]
    try:
        received = loop.run_until_complete(drain())
        assert received == [list(range(10))] * 50
        assert len(wakes) == 10, f"{len(wakes)} wake-ups of the event loop for 10 events to 50 subscribers"
        for s in subs:
            s.close()
        assert bus.subscribers == 0
    finally:
        loop.close()


@pytest.mark.timeout(60)
def test_a_heads_state_is_rendered_once_per_change_for_any_number_of_readers(live):
    from pantilt_service.schemas import HeadOut
    render = live.app.state.head_json
    before = render.rendered
    with httpx.Client(base_url=live.url + "/api/v1", timeout=15) as c:
        bodies = [c.get(f"/heads/{HEAD}").content for _ in range(30)]
        rendered = render.rendered - before     # before the list: a poll just after the last read renders it anew
        listed = c.get("/heads")
    # the idle head is polled every 0.6 s (each poll stamps the state's time): a few views at most
    assert rendered == len(set(bodies)) <= 10, (rendered, len(set(bodies)))
    view = json.loads(bodies[-1])
    assert view == HeadOut.model_validate(view).model_dump(mode="json")     # the response model's shape
    assert view["id"] == HEAD and view["connected"] is True and view["pan"]["steps"] is not None
    assert listed.status_code == 200 and [h["id"] for h in listed.json()] == [HEAD]
    assert listed.headers["content-type"] == "application/json"
    # a change is seen at once
    live.client.post(f"/heads/{HEAD}/move", json={"pan_steps": 300})
    live.wait_idle(HEAD)
    end = time.monotonic() + 5
    while live.client.get(f"/heads/{HEAD}").json()["pan"]["steps"] != 300:
        assert time.monotonic() < end, "the state read did not follow the move"
        time.sleep(0.05)


def test_a_subscriptions_waits_share_one_timer_and_still_time_out():
    """A stream waits for each event with a timeout (its keep-alive); setting and cancelling a timer
    per event, a hundred streams 17 times a second each, was a twentieth of the event loop's work."""
    from pantilt_service.core.events import EventBus
    bus = EventBus()
    loop = asyncio.new_event_loop()
    timers = []
    real = loop.call_at

    def counted(*a, **kw):
        timers.append(a)
        return real(*a, **kw)
    loop.call_at = counted

    async def run():
        sub = bus.subscribe()
        got = []

        async def feed():
            for n in range(30):
                await asyncio.sleep(0.01)
                bus.publish({"type": "probe", "n": n})
        feeding = asyncio.ensure_future(feed())
        while len(got) < 30:
            ev = await sub.get(timeout=5.0)
            assert ev is not None, "timed out while events came"
            got.append(ev["n"])
        await feeding
        t0 = loop.time()
        assert await sub.get(timeout=0.2) is None            # nothing more: the wait runs out
        waited = loop.time() - t0
        sub.close()
        return got, waited
    try:
        got, waited = loop.run_until_complete(run())
    finally:
        loop.close()
    assert got == list(range(30))
    assert 0.19 <= waited < 2.0, waited
    waits = [t for t in timers if getattr(t[1], "__name__", "") != "_set_result_unless_cancelled"]   # (not sleep's)
    assert len(waits) <= 3, f"{len(waits)} timers for 31 waits"
