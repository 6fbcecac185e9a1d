"""A Zenoh session from the --listen / --connect endpoints every live command takes.

Without endpoints Zenoh's LAN defaults apply (peer mode, multicast scouting finds the others).
With any explicit endpoint the session uses exactly those: multicast scouting and gossip off
and no listener beyond the ones given, so that nothing is sent anywhere else (a test on
127.0.0.1 stays there, a site without multicast works through a router). An explicit --connect
that nothing answers within CONNECT_TIMEOUT_MS is an error at start, not a silent wait.
"""

from __future__ import annotations

import json
import re

from kinfuse.errors import UsageError

MODES = ("peer", "router", "client")
CONNECT_TIMEOUT_MS = 3000
# A dead peer's TCP link closes at once (its liveliness token goes within milliseconds); the lease
# is for links that go silent (a cable pulled, a PC frozen): 1 s instead of Zenoh's 10, so that
# the fuser stops waiting for such a sensor soon, with keep-alives every 250 ms.
LEASE_MS = 1000
# <protocol>/<host>:<port>[?metadata][#config], the Zenoh endpoint syntax for IP links
_IP_LINKS = ("tcp", "udp", "tls", "quic", "ws")
_IP_ENDPOINT = re.compile(r"^(\w+)/(\[[0-9A-Fa-f:.%\w]+\]|[\w.\-]+):(\d{1,5})([?#].*)?$")
_OTHER = re.compile(r"^(unixsock-stream|unixpipe|serial|vsock)/\S+$")


def check_endpoint(endpoint: str, option: str) -> str:
    """`endpoint` if it reads as a Zenoh endpoint, else a UsageError naming the option."""
    m = _IP_ENDPOINT.match(endpoint)
    if m and m.group(1) in _IP_LINKS:
        if int(m.group(3)) > 65535:
            raise UsageError(f"{option} {endpoint}: port {m.group(3)} is beyond 65535")
        return endpoint
    if _OTHER.match(endpoint):
        return endpoint
    raise UsageError(f"{option} {endpoint!r}: expected a Zenoh endpoint like tcp/127.0.0.1:7447 "
                     f"(<protocol>/<host>:<port>, protocol one of {', '.join(_IP_LINKS)})")


def session_config(listen=(), connect=(), mode: str = "peer"):
    """The zenoh.Config for these endpoints and mode (see the module docstring)."""
    import zenoh

    if mode not in MODES:
        raise UsageError(f"unknown Zenoh mode {mode!r} (choose {', '.join(MODES)})")
    listen = [check_endpoint(e, "--listen") for e in listen]
    connect = [check_endpoint(e, "--connect") for e in connect]
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    if listen or connect:
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps(listen))
        config.insert_json5("connect/endpoints", json.dumps(connect))
        if connect:
            config.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
            config.insert_json5("connect/exit_on_failure", "true")
    if listen:
        config.insert_json5("listen/exit_on_failure", "true")
    return config


def _reason(error: Exception) -> str:
    """Zenoh's message without its source locations (" at /root/.cargo/...rs:61.")."""
    text = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", str(error))
    return " ".join(text.split()).strip(" .[]")


def open_session(listen=(), connect=(), mode: str = "peer"):
    """An open zenoh.Session (close it, or use it as a context manager); a bad endpoint, a port
    in use or an unreachable --connect is a one-line UsageError."""
    import zenoh

    config = session_config(listen, connect, mode)
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        reason = _reason(e)
        if "Address already in use" in reason:
            raise UsageError(f"--listen {' '.join(listen)}: port already in use (another "
                             "kinfuse or Zenoh process listens there)") from None
        if "Unable to connect" in reason:
            raise UsageError(f"--connect {' '.join(connect)}: nothing answered within "
                             f"{CONNECT_TIMEOUT_MS / 1000:g} s (is the router or fuser running "
                             "and reachable?)") from None
        raise UsageError(f"cannot open a Zenoh session ({reason})") from None


def run_router(listen=(), connect=(), stop=None, on_ready=None, poll_s: float = 0.1) -> None:
    """A session in router mode, open until `stop()` says so (polled every poll_s)."""
    import time

    with open_session(listen, connect, mode="router"):
        if on_ready is not None:
            on_ready()
        while stop is None or not stop():
            time.sleep(poll_s)
