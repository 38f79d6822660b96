"""A validation failure (pydantic's error list) as a refusal people can read: REST's 422, an MQTT reply.

``detail`` names the field as the caller wrote it ("speed.pan_deg_s", "world #3") and says what is
wrong in the rule's own words, without the validator's "Value error, " prefix; ``errors`` keeps
pydantic's ``loc``/``msg``/``type`` per error for programs.
"""

from __future__ import annotations

MAX_ERRORS = 50   # validation errors listed (a body of thousands of bad items would list them all)
MAX_ECHO = 120    # characters of a name or value a client sent that an error message repeats
SHOWN = 5         # errors the detail sentence names

_PREFIXES = ("Value error, ", "Assertion failed, ")


def clip(s: str, n: int = MAX_ECHO) -> str:
    """``s``, or its first ``n`` characters and how many more there were (a 900 kB field name)."""
    return s if len(s) <= n else f"{s[:n]}... ({len(s) - n} more characters)"


def plain(msg: str) -> str:
    """A validator's message without pydantic's prefix: the rule's words only."""
    for p in _PREFIXES:
        if msg.startswith(p):
            return msg[len(p):]
    return msg


def field_words(loc, drop: tuple = ()) -> str:
    """``("body", "world", 2)`` as "world #3": the field's name, list items counted from 1."""
    words: list[str] = []
    for x in loc:
        if x in drop and not words:
            continue
        if isinstance(x, int) and words:
            words[-1] += f" #{x + 1}"
        else:
            words.append(clip(str(x)))
    return ".".join(words)


def validation_body(errors: list[dict], *, drop: tuple = (), kind: str = "validation",
                    fallback: str = "invalid request") -> dict:
    """``{"detail", "error", "errors"[, "errors_total"]}`` for pydantic's ``errors()``."""
    parts = []
    for err in errors[:SHOWN]:
        where = field_words(err.get("loc", ()), drop)
        msg = clip(plain(str(err.get("msg", "invalid"))), 400)
        parts.append(f"{where}: {msg}" if where else msg)
    clean = [{"loc": [clip(str(x)) for x in err.get("loc", ())], "msg": clip(plain(str(err.get("msg", ""))), 400),
              "type": str(err.get("type", ""))} for err in errors[:MAX_ERRORS]]
    body = {"detail": "; ".join(parts) or fallback, "error": kind, "errors": clean}
    if len(errors) > MAX_ERRORS:
        body["errors_total"] = len(errors)
    return body
