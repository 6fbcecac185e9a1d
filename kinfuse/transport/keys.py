"""Key expressions of a live rig and the names that go into them.

    kinfuse/<rig>/<sensor>/header        a sensor's body-stream header (put, and a queryable)
    kinfuse/<rig>/<sensor>/bodies        one body-stream frame line per message
    kinfuse/<rig>/fused/header           the fused JSONL header (put, and a queryable)
    kinfuse/<rig>/fused                  one fused frame line per message
    kinfuse/<rig>/<sensor>/publisher/<id>   liveliness token of the process publishing <sensor>
"""

from __future__ import annotations

from kinfuse.errors import UsageError

ROOT = "kinfuse"
FUSED = "fused"  # a chunk of its own under the rig: no sensor may be called so
# Zenoh's key-expression syntax: chunks split by '/', '*' and '$' are wildcards, '#' and '?'
# delimit a selector's parameters; '@' starting a chunk is Zenoh's verbatim (admin) space.
_RESERVED = set("/*$#?")


def check_name(name: str, what: str) -> str:
    """`name` (a rig or a sensor) if it can be one chunk of a key expression, else a UsageError."""
    bad = sorted(set(name) & _RESERVED)
    if not name or bad or name.startswith("@") or not name.isprintable() or name != name.strip():
        why = ("is empty" if not name else f"contains {' '.join(bad)}" if bad
               else "starts with @" if name.startswith("@") else "has spaces at its ends or "
               "unprintable characters")
        raise UsageError(f"{what} name {name!r} {why}: a name is one Zenoh key-expression chunk "
                         "(no / * $ # ?, not empty)")
    if what == "sensor" and name == FUSED:
        raise UsageError(f"sensor name {name!r} is reserved (kinfuse/<rig>/{FUSED} carries the "
                         "fused output)")
    return name


def header_key(rig: str, sensor: str) -> str:
    return f"{ROOT}/{rig}/{sensor}/header"


def bodies_key(rig: str, sensor: str) -> str:
    return f"{ROOT}/{rig}/{sensor}/bodies"


def token_key(rig: str, sensor: str, publisher: str) -> str:
    return f"{ROOT}/{rig}/{sensor}/publisher/{publisher}"


def fused_key(rig: str) -> str:
    return f"{ROOT}/{rig}/{FUSED}"


def fused_header_key(rig: str) -> str:
    return f"{ROOT}/{rig}/{FUSED}/header"


def rig_pattern(rig: str, leaf: str) -> str:
    """Every sensor's `leaf` key of a rig: kinfuse/<rig>/*/<leaf> (also matches fused/header)."""
    return f"{ROOT}/{rig}/*/{leaf}"


def tokens_pattern(rig: str) -> str:
    return f"{ROOT}/{rig}/*/publisher/*"


def sensor_of(key: str) -> str:
    """The sensor chunk of a kinfuse/<rig>/<sensor>/... key."""
    parts = str(key).split("/")
    return parts[2] if len(parts) > 3 else ""


def publisher_of(token: str) -> str:
    return str(token).rsplit("/", 1)[-1]
