"""Reading a TOML file with errors a person can act on (rig files, service configurations)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from .errors import ConfigError


def load_toml(path: str | Path, what: str) -> dict:
    """The parsed table of ``path``; ``what`` names the file in errors ("rig file", "configuration file")."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"{what} {path} is a directory, not a file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{what} {path} is not valid TOML: {e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{what} {path} is not UTF-8 text") from None


def number_at(table, key, where, default=None, *, positive=False, nonneg=False, integer=False):
    """``table[key]`` as a finite number (``int`` with ``integer``), or ``default`` when the key is absent
    (absent without a default: refused); ``ConfigError`` naming ``where.key`` otherwise."""
    full = f"{where}.{key}"
    if key not in table:
        if default is None:
            raise ConfigError(f"missing key '{full}'", full)
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{full} must be a number, not {v!r}", full)
    if integer and (not isinstance(v, int) and not float(v).is_integer()):
        raise ConfigError(f"{full} must be a whole number, not {v!r}", full)
    if positive and v <= 0:
        raise ConfigError(f"{full} must be positive, not {v!r}", full)
    if nonneg and v < 0:
        raise ConfigError(f"{full} must not be negative, not {v!r}", full)
    return int(v) if integer else float(v)
