"""Schedules of automated runs (spec section 7's ``[[heads.schedules]]``): parsing, and when one is due.

Pure values and functions; the thread that starts the runs is :mod:`pantilt_service.core.scheduler`.

A schedule has a kind ("verify" or "calibrate") and at least one trigger: ``every`` (a duration such
as "90m", "6h", "7d", "1h30m"), ``cron`` (five fields "m h dom mon dow", local time, as crontab(5)
reads them) and/or ``after = "reset"`` (when the unit comes back after being unreachable, as a power
cycle leaves it re-homed, or when anything reports it reset). ``every`` and ``cron`` exclude each other.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from datetime import datetime, timedelta

from calibration.errors import ConfigError

KINDS = ("verify", "calibrate")
ON_DRIFT = ("notify", "recalibrate")
AFTER = ("reset",)
#: the stations of a verification (calibration.verify's MIN_STATIONS..MAX_STATIONS)
VERIFY_STATIONS = (5, 9)
KEYS = ("kind", "every", "cron", "after", "stations", "on_drift", "drift_px", "quiet", "board_free",
        "pan_range_deg", "tilt_range_deg", "calibrate_stations", "enabled")
#: what GET adds to each schedule; a PUT of what GET gave is accepted (these are ignored)
READ_ONLY = ("index", "status")
DEFAULT_QUIET = "5m"
MAX_DURATION_S = 366 * 86400.0

_UNITS = {"s": 1.0, "m": 60.0, "h": 3600.0, "d": 86400.0}
_DURATION = re.compile(r"([0-9]+(?:\.[0-9]+)?)\s*([smhd])")


def parse_duration(text, key: str, *, allow_zero: bool = False) -> float:
    """Seconds in a duration such as "90m", "6h", "7d", "1h30m", "45s"; ConfigError naming ``key``."""
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"{key} must be a duration such as \"90m\", \"6h\" or \"7d\", not {text!r}", key)
    s = text.strip().lower()
    pos, total = 0, 0.0
    for m in _DURATION.finditer(s):
        if s[pos:m.start()].strip():
            break
        total += float(m.group(1)) * _UNITS[m.group(2)]
        pos = m.end()
    if pos == 0 or s[pos:].strip():
        raise ConfigError(f"{key} {text!r} is not a duration: give numbers with units s, m, h or d, such as "
                          "\"90m\", \"6h\", \"7d\" or \"1h30m\"", key)
    if not math.isfinite(total) or total > MAX_DURATION_S or (total < 1.0 and not (allow_zero and total == 0)):
        raise ConfigError(f"{key} {text!r} must be between 1 s and 366 days", key)
    return total


# -- cron ---------------------------------------------------------------------------------------

#: the shortest time between two runs a schedule may ask for: each run leases the head for a minute or more,
#: and a head kept leased (or an event log filled with "waiting") is no longer the operators'
MIN_INTERVAL_S = 300.0
_CRON_FIELDS = (("minute", "0-59"), ("hour", "0-23"), ("day-of-month", "1-31"), ("month", "1-12 or jan-dec"),
                ("day-of-week", "0-7 or sun-sat"))


class Cron:
    """A crontab(5) time (five fields, local time) read by cronsim (a well-kept parser and evaluator): which
    whole minutes match, and the first one after a time."""

    def __init__(self, text: str):
        from cronsim import CronSim
        self.text = text
        self._sim = CronSim
        parsed = CronSim(text, datetime(2000, 1, 1))   # refuses what can't be (a field, or 30 February)
        self.minutes, self.hours = frozenset(parsed.minutes), frozenset(parsed.hours)

    def next_after(self, t: datetime) -> datetime | None:
        """The first whole minute strictly after ``t`` that matches (None: none before the year 9999)."""
        try:
            return next(self._sim(self.text, t.replace(second=0, microsecond=0)))
        except (StopIteration, OverflowError, ValueError):
            return None

    def matches(self, t: datetime) -> bool:
        return self.next_after(t.replace(second=0, microsecond=0) - timedelta(minutes=1)) == \
            t.replace(second=0, microsecond=0)

    def shortest_gap_s(self) -> float:
        """The shortest time between two matches: within a day, and across midnight when two days in a row match."""
        times = sorted(h * 60 + m for h in self.hours for m in self.minutes)
        gaps = [b - a for a, b in zip(times, times[1:])]
        across = times[0] + 1440 - times[-1]
        if 60.0 * across < MIN_INTERVAL_S and (not gaps or across < min(gaps)):
            days = self._sim(f"0 0 {' '.join(self.text.split()[2:])}", datetime(2000, 1, 1))
            last = None
            for _ in range(3000):   # eight years of matching days at most: a pair of consecutive ones, or none
                try:
                    d = next(days)
                except (StopIteration, OverflowError, ValueError):
                    break
                if last is not None and d - last == timedelta(days=1):
                    gaps.append(across)
                    break
                last = d
        return 60.0 * min(gaps) if gaps else 86400.0


def parse_cron(text, key: str) -> Cron:
    """A five-field cron expression ("m h dom mon dow", as crontab(5)); ConfigError naming ``key`` and the field
    that is wrong (a day-of-month that never falls in the months given, such as 30 February, too)."""
    from cronsim import CronSimError
    if not isinstance(text, str):
        raise ConfigError(f"{key} must be a cron expression such as \"0 3 * * *\", not {text!r}", key)
    parts = text.split()
    if len(parts) != 5:
        raise ConfigError(f"{key} {text!r} must have five fields (minute hour day-of-month month day-of-week), "
                          f"not {len(parts)}", key)
    if not text.isascii():
        raise ConfigError(f"{key} {text!r}: a cron field is not a number (ASCII digits), a range or a name", key)
    try:
        return Cron(" ".join(parts))
    except CronSimError as e:
        reason = str(e).lower()
        for name, values in _CRON_FIELDS:
            if name in reason:
                more = (" or never falls in the months given (such as 30 February)" if name == "day-of-month"
                        else "")
                raise ConfigError(f"{key} {text!r}: the {name} field is not valid{more}: use {values}, *, a-b, "
                                  "*/n, a-b/n or lists with ','", key) from None
        raise ConfigError(f"{key} {text!r} is not a cron expression: {e}", key) from None


# -- schedules ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Schedule:
    """One ``[[heads.schedules]]`` entry, validated (see :func:`parse_schedule`)."""
    kind: str = "verify"
    every: str | None = None
    cron: str | None = None
    after: str | None = None
    stations: int | None = None
    on_drift: str = "notify"
    drift_px: float = 1.0
    quiet: str = DEFAULT_QUIET
    board_free: bool = False
    pan_range_deg: tuple[float, float] | None = None
    tilt_range_deg: tuple[float, float] | None = None
    calibrate_stations: int | None = None
    enabled: bool = True
    every_s: float | None = field(default=None, compare=False, repr=False)
    quiet_s: float = field(default=300.0, compare=False, repr=False)
    cron_spec: Cron | None = field(default=None, compare=False, repr=False)

    def as_dict(self) -> dict:
        """The keys of section 7 (those set), as TOML or a PUT body gives them."""
        out = {}
        for k in KEYS:
            v = getattr(self, k)
            if v is None or (k == "quiet" and v == DEFAULT_QUIET) or (k == "enabled" and v) \
                    or (k == "board_free" and not v):
                continue
            if k == "on_drift" and self.kind != "verify":
                continue
            out[k] = list(v) if isinstance(v, tuple) else v
        return out

    def signature(self) -> str:
        """Stable text of what the schedule is: its last start is kept under it (a changed schedule starts afresh)."""
        return json.dumps(self.as_dict(), sort_keys=True)

    def describe(self) -> str:
        when = [f"every {self.every}" if self.every else None, f"cron {self.cron!r}" if self.cron else None,
                f"after a {self.after}" if self.after else None]
        return f"{self.kind} " + " and ".join(w for w in when if w)


def _operator_words(where: str) -> str:
    """A key as the operator counts: ``heads[0].schedules[1].cron`` is "head 1's schedule 2's cron",
    ``schedules[1]`` "schedule 2"; a key without a place in a list stays as it is."""
    found = re.findall(r"(heads|schedules)\[([0-9]+)\]", where)
    if not found:
        return where
    words = "'s ".join(f"{'head' if name == 'heads' else 'schedule'} {int(i) + 1}" for name, i in found)
    field = re.sub(r"^.*\]\.?", "", where)
    return f"{words}'s {field}" if field else words


def parse_schedule(t, where: str) -> Schedule:
    """Validate one schedule table (TOML) or object (JSON); every error names its key (``where.key``)."""
    if not isinstance(t, dict):
        raise ConfigError(f"{where} must be a table (an object) with the keys of a schedule", where)
    unknown = sorted(k for k in t if k not in KEYS and k not in READ_ONLY)
    if unknown:
        more = f" (and {', '.join(repr(str(k)[:40]) for k in unknown[1:5])})" if len(unknown) > 1 else ""
        raise ConfigError(f"unknown key {where}.{str(unknown[0])[:40]}{more}; a schedule takes {', '.join(KEYS)}",
                          f"{where}.{unknown[0]}")
    kind = t.get("kind", "verify")
    if kind not in KINDS:
        raise ConfigError(f"{where}.kind must be one of {', '.join(KINDS)}, not {kind!r}", f"{where}.kind")
    every = t.get("every")
    every_s = None if every is None else parse_duration(every, f"{where}.every")
    if every_s is not None and every_s < MIN_INTERVAL_S:
        raise ConfigError(f"{_operator_words(where)}: every = {every!r} is too often; a scheduled run leases the "
                          f"head, so runs may come at most every {MIN_INTERVAL_S / 60:g} minutes (such as "
                          "\"30m\", \"6h\" or \"7d\")", f"{where}.every")
    cron = t.get("cron")
    cron_spec = None if cron is None else parse_cron(cron, f"{where}.cron")
    if cron_spec is not None and cron_spec.shortest_gap_s() < MIN_INTERVAL_S:
        gap = cron_spec.shortest_gap_s() / 60
        raise ConfigError(f"{_operator_words(where)}: cron = {cron!r} starts runs {gap:g} minute{'' if gap == 1 else 's'} "
                          f"apart; a scheduled run leases the head, so runs may come at most every "
                          f"{MIN_INTERVAL_S / 60:g} minutes (such as \"*/30 * * * *\" or \"0 3 * * *\")",
                          f"{where}.cron")
    if every is not None and cron is not None:
        raise ConfigError(f"{where}.cron and {where}.every are both set; give one of them", f"{where}.cron")
    after = t.get("after")
    if after is not None and after not in AFTER:
        raise ConfigError(f"{where}.after must be \"reset\" (run after the unit was reset or re-homed), "
                          f"not {after!r}", f"{where}.after")
    if every is None and cron is None and after is None:
        raise ConfigError(f"{where}.every is missing, and so are .cron and .after: a schedule needs a trigger "
                          "(every = \"6h\", cron = \"0 3 * * *\" or after = \"reset\")", f"{where}.every")
    stations = t.get("stations")
    lo, hi = VERIFY_STATIONS if kind == "verify" else (9, 400)
    if stations is not None and (isinstance(stations, bool) or not isinstance(stations, int)
                                 or not lo <= stations <= hi):
        raise ConfigError(f"{where}.stations must be a whole number in {lo}..{hi} for a {kind} schedule, "
                          f"not {stations!r}", f"{where}.stations")
    cal_stations = t.get("calibrate_stations")
    if cal_stations is not None and (isinstance(cal_stations, bool) or not isinstance(cal_stations, int)
                                     or not 9 <= cal_stations <= 400):
        raise ConfigError(f"{where}.calibrate_stations must be a whole number in 9..400, not {cal_stations!r}",
                          f"{where}.calibrate_stations")
    on_drift = t.get("on_drift", "notify")
    if on_drift not in ON_DRIFT:
        raise ConfigError(f"{where}.on_drift must be one of {', '.join(ON_DRIFT)}, not {on_drift!r}",
                          f"{where}.on_drift")
    if "on_drift" in t and kind != "verify":
        raise ConfigError(f"{where}.on_drift is for verify schedules (a calibrate schedule recalibrates anyway)",
                          f"{where}.on_drift")
    drift_px = t.get("drift_px", 1.0)
    if isinstance(drift_px, bool) or not isinstance(drift_px, (int, float)) or not math.isfinite(drift_px) \
            or not 0 < drift_px <= 1000:
        raise ConfigError(f"{where}.drift_px must be pixels in (0, 1000], not {drift_px!r}", f"{where}.drift_px")
    quiet = t.get("quiet", DEFAULT_QUIET)
    quiet_s = 0.0 if quiet == "0" else parse_duration(quiet, f"{where}.quiet", allow_zero=True)
    flags = {}
    for k, default in (("board_free", False), ("enabled", True)):
        v = t.get(k, default)
        if not isinstance(v, bool):
            raise ConfigError(f"{where}.{k} must be true or false, not {v!r}", f"{where}.{k}")
        flags[k] = v
    ranges = {}
    for k in ("pan_range_deg", "tilt_range_deg"):
        v = t.get(k)
        if v is not None:
            if not (isinstance(v, list) and len(v) == 2 and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and abs(x) <= 360
                    for x in v) and v[0] < v[1]):
                raise ConfigError(f"{where}.{k} must be [min, max] degrees within [-360, 360], min below max, "
                                  f"not {v!r}", f"{where}.{k}")
            v = (float(v[0]), float(v[1]))
        ranges[k] = v
    return Schedule(kind=kind, every=every, cron=cron, after=after, stations=stations, on_drift=on_drift,
                    drift_px=float(drift_px), quiet=quiet, board_free=flags["board_free"], **ranges,
                    calibrate_stations=cal_stations, enabled=flags["enabled"], every_s=every_s, quiet_s=quiet_s,
                    cron_spec=cron_spec)


MAX_SCHEDULES = 32


def parse_schedules(items, where: str) -> list[Schedule]:
    """A head's list of schedules (``where`` e.g. "heads[0].schedules")."""
    if not isinstance(items, list):
        raise ConfigError(f"{where} must be an array of tables ([[heads.schedules]]) / a JSON list", where)
    if len(items) > MAX_SCHEDULES:
        raise ConfigError(f"{where} has {len(items)} schedules; at most {MAX_SCHEDULES}", where)
    return [parse_schedule(t, f"{where}[{i}]") for i, t in enumerate(items)]


def next_due(s: Schedule, last_start: float | None, anchor: float) -> float | None:
    """When the time trigger of ``s`` is next due (Unix seconds), from its last start (None: never) and
    ``anchor`` (when the schedule came into force: the service's start or the PUT); None without one.

    ``every``: ``every`` after the last start, or after the anchor (a new schedule does not fire at once).
    ``cron``: the first matching minute after the later of the two (local time).
    """
    if s.every_s is not None:
        return (anchor if last_start is None else last_start) + s.every_s
    if s.cron_spec is not None:
        ref = anchor if last_start is None else max(last_start, anchor)
        t = s.cron_spec.next_after(datetime.fromtimestamp(ref))
        return None if t is None else t.timestamp()
    return None
