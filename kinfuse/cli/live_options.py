"""The options every command that speaks Zenoh takes (one definition, one help text)."""

from __future__ import annotations

import typer

NETWORK_PANEL = "Network (Zenoh)"


def listen_option():
    return typer.Option([], "--listen", "-l", metavar="ENDPOINT", help="Zenoh endpoint to listen on, "
                        "e.g. tcp/0.0.0.0:7447; repeatable. With any --listen or --connect, "
                        "only those are used (no multicast scouting).",
                        rich_help_panel=NETWORK_PANEL)


def connect_option():
    return typer.Option([], "--connect", "-c", metavar="ENDPOINT", help="Zenoh endpoint to connect to "
                        "(a router, a fuser, a peer), e.g. tcp/192.168.1.10:7447; repeatable. "
                        "Nothing answering within 3 s is an error.",
                        rich_help_panel=NETWORK_PANEL)
