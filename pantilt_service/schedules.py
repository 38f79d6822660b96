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

_CRON_FIELDS = (("minute", 0, 59), ("hour", 0, 23), ("day of month", 1, 31), ("month", 1, 12),
                ("day of week", 0, 7))
_MONTHS = {m: i + 1 for i, m in enumerate(("jan", "feb", "mar", "apr", "may", "jun", "jul", "aug", "sep", "oct",
                                           "nov", "dec"))}
_DAYS = {d: i for i, d in enumerate(("sun", "mon", "tue", "wed", "thu", "fri", "sat"))}


@dataclass(frozen=True)
class Cron:
    """A parsed crontab(5) time: the sets of minutes, hours, days of month, months and days of week
    (0 = Sunday) it matches. When both day fields are restricted, a day matches either (as cron does)."""
    minutes: frozenset
    hours: frozenset
    days: frozenset
    months: frozenset
    weekdays: frozenset
    days_any: bool
    weekdays_any: bool

    def day_matches(self, d) -> bool:
        if d.month not in self.months:
            return False
        dom = d.day in self.days
        dow = (d.isoweekday() % 7) in self.weekdays
        if self.days_any or self.weekdays_any:
            return dom and dow
        return dom or dow

    def matches(self, t: datetime) -> bool:
        return self.day_matches(t) and t.hour in self.hours and t.minute in self.minutes

    def next_after(self, t: datetime) -> datetime | None:
        """The first whole minute strictly after ``t`` that matches (None if none within 8 years)."""
        start = (t.replace(second=0, microsecond=0) + timedelta(minutes=1))
        day = start.replace(hour=0, minute=0)
        for k in range(8 * 366 + 1):
            d = day + timedelta(days=k)
            if not self.day_matches(d):
                continue
            for h in sorted(self.hours):
                for m in sorted(self.minutes):
                    c = d.replace(hour=h, minute=m)
                    if c >= start:
                        return c
        return None


def parse_cron(text, key: str) -> Cron:
    """A five-field cron expression ("m h dom mon dow": ``*``, ``a``, ``a-b``, ``*/n``, ``a-b/n``, lists with ``,``;
    month and weekday names); ConfigError naming ``key`` and the field that is wrong."""
    if not isinstance(text, str):
        raise ConfigError(f"{key} must be a cron expression such as \"0 3 * * *\", not {text!r}", key)
    parts = text.split()
    if len(parts) != 5:
        raise ConfigError(f"{key} {text!r} must have five fields (minute hour day-of-month month day-of-week), "
                          f"not {len(parts)}", key)
    sets = []
    for part, (name, lo, hi), names in zip(parts, _CRON_FIELDS, (None, None, None, _MONTHS, _DAYS)):
        sets.append(_cron_field(part, name, lo, hi, names, key, text))
    weekdays = frozenset(0 if d == 7 else d for d in sets[4])
    return Cron(frozenset(sets[0]), frozenset(sets[1]), frozenset(sets[2]), frozenset(sets[3]), weekdays,
                days_any=parts[2].startswith("*"), weekdays_any=parts[4].startswith("*"))


def _cron_field(part, name, lo, hi, names, key, text) -> set:
    def value(v: str) -> int:
        low = v.lower()
        if names is not None and low in names:
            return names[low]
        if not (v.isascii() and v.isdigit()):
            raise ConfigError(f"{key} {text!r}: the {name} field has {v!r}, not a number"
                              + (f" or a name ({', '.join(names)})" if names else ""), key)
        n = int(v)
        if not lo <= n <= hi:
            raise ConfigError(f"{key} {text!r}: the {name} field's {n} is outside {lo}-{hi}", key)
        return n

    out: set = set()
    for item in part.split(","):
        rng, _, step = item.partition("/")
        if step:
            if not (step.isascii() and step.isdigit()) or int(step) == 0:
                raise ConfigError(f"{key} {text!r}: the {name} field's step {step!r} must be a whole number >= 1",
                                  key)
        n = int(step) if step else 1
        if rng == "*":
            a, b = lo, hi
        elif "-" in rng:
            x, _, y = rng.partition("-")
            a, b = value(x), value(y)
            if a > b:
                raise ConfigError(f"{key} {text!r}: the {name} field's range {rng!r} is inverted", key)
        elif rng:
            a = value(rng)
            b = hi if step else a
        else:
            raise ConfigError(f"{key} {text!r}: the {name} field has an empty item", key)
        out.update(range(a, b + 1, n))
    return out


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
    cron = t.get("cron")
    cron_spec = None if cron is None else parse_cron(cron, f"{where}.cron")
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
