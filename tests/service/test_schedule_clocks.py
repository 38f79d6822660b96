"""Schedules over the API: each keeps its own clock when the list is saved with another changed, and a
schedule that would keep the head leased (runs closer than five minutes) is refused in the operator's words."""

from __future__ import annotations

import time

import pytest

from tests.service.conftest import Live, SimPool, make_config

HEAD = "ptu1"


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    from pantilt_service.app import create_app
    pool = SimPool()
    sim = pool("flir-ptu", camera=False, baudrate=38400)
    lv = Live(create_app(make_config([sim]), store_path=tmp_path_factory.mktemp("sched") / "pantilt.db"))
    lv.wait_connected(HEAD)
    yield lv
    lv.stop()
    pool.close()


def statuses(c) -> list[dict]:
    return [s["status"] for s in c.get(f"/heads/{HEAD}/schedules").json()]


def test_saving_one_schedule_keeps_the_others_clocks(live):
    c = live.client
    a, b = {"kind": "verify", "every": "6h", "stations": 5}, {"kind": "verify", "every": "7d", "stations": 5}
    assert c.put(f"/heads/{HEAD}/schedules", json=[a, b]).status_code == 200
    before = statuses(c)
    real = time.time
    live.service.scheduler.clock = lambda: real() + 3600   # an hour later, the admin changes the second
    try:
        changed = {**b, "every": "2d"}
        new = {"kind": "verify", "cron": "0 3 * * *", "stations": 5}
        r = c.put(f"/heads/{HEAD}/schedules", json=[new, a, changed])   # and adds one in front
        assert r.status_code == 200, r.text
        after = statuses(c)
        assert after[1]["next_due"] == before[0]["next_due"]              # the first one's clock goes on
        assert after[1]["last_started"] == before[0]["last_started"]
        due_b = time.strptime(after[2]["next_due"], "%Y-%m-%dT%H:%M:%SZ")
        assert abs(time.mktime(due_b) - time.mktime(time.gmtime(real() + 3600 + 2 * 86400))) <= 2   # from now on
    finally:
        live.service.scheduler.clock = real
        c.put(f"/heads/{HEAD}/schedules", json=[])


@pytest.mark.parametrize("schedule, key, says", [
    ({"every": "1s"}, "every", "every = '1s' is too often"),
    ({"cron": "* * * * *"}, "cron", "1 minute apart"),
    ({"cron": "0 0 30 2 *"}, "cron", "never falls in the months given"),
])
def test_a_schedule_too_often_is_refused_naming_its_key(live, schedule, key, says):
    c = live.client
    r = c.put(f"/heads/{HEAD}/schedules", json=[{"kind": "verify", "every": "6h"}, {"kind": "verify", **schedule}])
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert says in detail and key in detail and ("schedule 2" in detail or "schedules[1]" in detail), detail
    assert c.get(f"/heads/{HEAD}/schedules").json() == []   # nothing stored
