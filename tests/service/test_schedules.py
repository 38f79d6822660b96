"""Schedules as configured (spec section 7): durations, the cron matcher, when a schedule is due, and the
configuration's errors naming their key."""

from __future__ import annotations

from datetime import datetime

import pytest

from pantilt_service.config_file import load_config
from pantilt_service.core.scheduler import configured_schedules
from pantilt_service.core.errors import ConfigError
from pantilt_service.core.schedules import next_due, parse_cron, parse_duration, parse_schedule


def test_durations():
    assert parse_duration("90m", "k") == 5400
    assert parse_duration("6h", "k") == 21600
    assert parse_duration("7d", "k") == 7 * 86400
    assert parse_duration("1h30m", "k") == 5400
    assert parse_duration(" 1.5h ", "k") == 5400
    assert parse_duration("45s", "k") == 45
    for bad in ("", "6", "6 hours", "h", "1h 2x", "-1h", "0s", "400d", 6, None, "\u0663h", "\u00b2h"):
        with pytest.raises(ConfigError) as e:
            parse_duration(bad, "heads[0].schedules[0].every")
        assert e.value.key == "heads[0].schedules[0].every"
    assert parse_duration("0s", "k", allow_zero=True) == 0


def when(s: str) -> datetime:
    return datetime.fromisoformat(s)


@pytest.mark.parametrize("expr, at, expected", [
    ("0 3 * * *", "2026-12-17 02:59", "2026-12-17 03:00"),
    ("0 3 * * *", "2026-12-17 03:00", "2026-12-18 03:00"),          # strictly after
    ("*/15 * * * *", "2026-12-17 10:07:30", "2026-12-17 10:15"),
    ("5-10/5 8 * * *", "2026-12-17 08:06", "2026-12-17 08:10"),
    ("0 0 1 */3 *", "2026-02-10 00:00", "2026-04-01 00:00"),        # quarterly
    ("30 2 * * mon-fri", "2026-12-18 03:00", "2026-12-21 02:30"),    # Friday after 2:30 -> Monday
    ("0 12 * * 0", "2026-12-17 00:00", "2026-12-20 12:00"),         # Sunday as 0 ...
    ("0 12 * * 7", "2026-12-17 00:00", "2026-12-20 12:00"),         # ... and as 7
    ("0 0 13 * fri", "2026-12-01 00:00", "2026-12-04 00:00"),       # both day fields: either matches (cron's rule)
    ("0 0 29 2 *", "2026-03-01 00:00", "2028-02-29 00:00"),         # the next leap day
    ("0 9 * dec,jan *", "2026-11-30 10:00", "2026-12-01 09:00"),
    ("59 23 31 12 *", "2026-12-31 23:59", "2027-12-31 23:59"),
])
def test_cron_next_after(expr, at, expected):
    c = parse_cron(expr, "cron")
    nxt = c.next_after(when(at))
    assert nxt == when(expected)
    assert c.matches(nxt)


def test_cron_matches_only_its_minutes():
    c = parse_cron("0,30 9-17 * * 1-5", "cron")
    assert c.matches(when("2026-12-17 09:30")) and c.matches(when("2026-12-17 17:00"))
    assert not c.matches(when("2026-12-17 18:00")) and not c.matches(when("2026-12-19 10:00"))   # Saturday
    assert not c.matches(when("2026-12-17 09:15"))


@pytest.mark.parametrize("expr, says", [
    ("0 3 * *", "five fields"), ("0 24 * * *", "hour field"),
    ("60 * * * *", "minute field"), ("* * 0 * *", "day-of-month field"),
    ("* * * 13 *", "month field"), ("* * * * 8", "day-of-week field"),
    ("*/0 * * * *", "minute field"), ("5-1 * * * *", "minute field"), ("a * * * *", "minute field"),
    ("* * * * funday", "day-of-week field"), ("1,,2 * * * *", "minute field"),
    ("\u00b2 * * * *", "not a number"), ("*/\u0663 * * * *", "not a number"),      # digits int() can't take, or not ASCII
    ("0 0 30 2 *", "never falls in the months given"),   # a cron that never matches is refused, not rescanned
    ("0 0 31 4,6,9,11 *", "never falls in the months given"),
])
def test_cron_errors_name_the_field(expr, says):
    with pytest.raises(ConfigError, match=says) as e:
        parse_cron(expr, "heads[0].schedules[1].cron")
    assert e.value.key == "heads[0].schedules[1].cron"


def test_next_due():
    every = parse_schedule({"every": "6h"}, "s")
    assert next_due(every, None, 1000.0) == 1000.0 + 21600        # a new schedule waits its interval
    assert next_due(every, 5000.0, 9000.0) == 5000.0 + 21600      # else from its last start (kept over restarts)
    cron = parse_schedule({"cron": "0 3 * * *"}, "s")
    anchor = when("2026-12-17 10:00").timestamp()
    assert next_due(cron, None, anchor) == when("2026-12-18 03:00").timestamp()
    assert next_due(cron, when("2026-12-18 03:00").timestamp(), anchor) == when("2026-12-19 03:00").timestamp()
    assert next_due(parse_schedule({"after": "reset"}, "s"), None, anchor) is None


def test_schedules_in_the_configuration_file(tmp_path):
    path = tmp_path / "c.toml"
    head = '[[heads]]\nid = "ptu1"\nprotocol = "flir-ptu"\nport = "socket://127.0.0.1:1"\n'
    path.write_text(head + '[[heads.schedules]]\nkind = "verify"\nevery = "24h"\nstations = 7\n'
                    'on_drift = "recalibrate"\ndrift_px = 1.0\n'
                    '[[heads.schedules]]\nkind = "verify"\nafter = "reset"\nquiet = "2m"\n'
                    '[[heads.schedules]]\nkind = "calibrate"\ncron = "0 3 * * sun"\n')
    s = configured_schedules(load_config(path))["ptu1"]
    assert [x.kind for x in s] == ["verify", "verify", "calibrate"]
    assert s[0].every_s == 86400 and s[0].on_drift == "recalibrate" and s[0].stations == 7
    assert s[1].after == "reset" and s[1].quiet_s == 120 and s[1].every is None
    assert s[2].cron_spec.matches(when("2026-12-20 03:00"))
    for body, key in (('every = "24 hours"\n', "heads[0].schedules[0].every"),
                      ('cron = "0 3 * * * *"\n', "heads[0].schedules[0].cron"),
                      ('every = "1h"\non_drift = "email"\n', "heads[0].schedules[0].on_drift"),
                      ('every = "1h"\nstations = 3\n', "heads[0].schedules[0].stations"),
                      ('every = "1h"\ndrift_px = 0\n', "heads[0].schedules[0].drift_px"),
                      ('every = "1h"\nafter = "boot"\n', "heads[0].schedules[0].after"),
                      ('every = "1h"\ncron = "0 3 * * *"\n', "heads[0].schedules[0].cron"),
                      ('stations = 7\n', "heads[0].schedules[0].every"),
                      ('every = "1h"\nevry = "2h"\n', "heads[0].schedules[0].evry"),
                      ('kind = "calibrate"\nevery = "1h"\non_drift = "notify"\n', "heads[0].schedules[0].on_drift"),
                      ('every = "1h"\npan_range_deg = [20, -20]\n', "heads[0].schedules[0].pan_range_deg")):
        path.write_text(head + "[[heads.schedules]]\n" + body)
        with pytest.raises(ConfigError) as e:
            configured_schedules(load_config(path))   # what the service does as it starts
        assert e.value.key == key, (body, e.value)
        assert key in str(e.value)


@pytest.mark.parametrize("schedule, says", [
    ({"every": "1s"}, "every = '1s' is too often"), ({"every": "4m59s"}, "too often"),
    ({"cron": "* * * * *"}, "1 minute apart"), ({"cron": "*/4 * * * *"}, "4 minutes apart"),
    ({"cron": "0,3 9 * * *"}, "3 minutes apart"),
    ({"cron": "0,58 0,23 * * *"}, "2 minutes apart"),      # 23:58 and the next day's 00:00
])
def test_schedules_that_would_keep_the_head_leased_are_refused_naming_the_key(schedule, says):
    with pytest.raises(ConfigError, match=says) as e:
        parse_schedule(schedule, "schedules[1]")
    assert str(e.value).startswith("schedule 2: ")               # as the operator counts, not a path
    assert e.value.key == f"schedules[1].{next(iter(schedule))}"


def test_schedules_five_minutes_apart_or_more_are_taken():
    for ok in ({"every": "5m"}, {"cron": "*/5 * * * *"}, {"cron": "0,58 0,23 * * mon"},   # Monday 23:58, Tuesday no
               {"cron": "0 3 * * *"}, {"cron": "0 0 29 2 *"}):
        parse_schedule(ok, "schedules[0]")
