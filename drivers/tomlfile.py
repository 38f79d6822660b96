"""Reading a TOML file with errors a person can act on (rig files, service configurations)."""

from __future__ import annotations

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
