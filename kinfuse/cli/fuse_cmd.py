"""`kinfuse fuse`: every sensor's body stream in, one list of people per instant out."""

from __future__ import annotations

from pathlib import Path

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.cli.live_options import connect_option, listen_option
from kinfuse.cli.paths import check_paths
from kinfuse.errors import UsageError

PIPELINE_PANEL = "Pipeline"
LIVE_PANEL = "Live rig (--subscribe)"
FILTER_PANEL = "Filters"
BRIDGE_PANEL = "Bridges (OSC, LSL; docs/bridges.md)"
SURFACES_PANEL = "Interactive surfaces (docs/surfaces.md)"


def _parse_offsets(items: list[str]) -> dict[str, int | str]:
    offsets: dict[str, int | str] = {}
    for item in items:
        if item == "auto":
            offsets["*"] = "auto"
            continue
        sensor, sep, value = item.partition("=")
        try:
            if not sep or not sensor:
                raise ValueError
            offsets[sensor] = "auto" if value == "auto" else int(value)
            if offsets[sensor] != "auto" and not abs(offsets[sensor]) <= 10**16:
                raise ValueError  # beyond any clock (10^16 us is 317 years)
        except ValueError:
            raise UsageError(f"--time-offset {item!r}: expected SENSOR=USEC (like sensor1=160), "
                             "SENSOR=auto or auto") from None
    return offsets


def _offset_cells(t: dict | None) -> tuple[str, str]:
    """The offset used (ms, "auto" when estimated) and the estimate ("?" when the motion could
    not tell, "-" for the reference, whose clock is the master clock)."""
    if not t:
        return "-", "-"
    used = f"{t['used_usec'] / 1000:+.1f}" + (" auto" if t.get("auto") else "")
    est = t.get("estimated_usec")
    if t.get("reason") == "reference":
        return used, "-"
    return used, "?" if est is None else f"{est / 1000:+.1f}"


def _parse_weights(text: str | None):
    if text is None:
        return None
    try:
        weights = [float(x) for x in text.split(",")]
    except ValueError:
        weights = []
    if len(weights) != 4 or not all(0 <= w <= 1e6 for w in weights) or not any(weights):
        raise UsageError(f"--weights {text!r}: expected 4 numbers for NONE,LOW,MEDIUM,HIGH "
                         "(from 0 to 1e6, not all 0)")
    return weights


def _summary_table(summary) -> Table:
    """Per sensor: frames read, bodies fused, frames interpolated, bodies dropped by the filters
    (near / far / outside the area / weak), frames dropped for bad timestamps, the time offset
    used and the one the people's motion gives (when they differ)."""
    table = Table(box=box.SIMPLE_HEAD, padding=(0, 1), title_justify="left",
                  title=f"fused {console.plural(summary.frames, 'frame')} "
                        f"({summary.duration_s:.1f} s), "
                        f"{console.plural(summary.people, 'person', 'people')}, "
                        f"matcher {summary.matcher}")
    for name in ("sensor", "frames", "bodies", "interp", "dropped n/f/a/w", "bad ts",
                 "offset ms", "est ms"):
        table.add_column(name, justify="left" if name == "sensor" else "right",
                         style="bold cyan" if name == "sensor" else None)
    for sensor, s in summary.sensors.items():
        d = s.get("dropped", {})
        table.add_row(escape(sensor), str(s.get("frames", 0)), str(s.get("bodies_used", 0)),
                      str(s.get("interpolated", 0)),
                      f"{d.get('near', 0)}/{d.get('far', 0)}/{d.get('area', 0)}/{d.get('weak', 0)}",
                      str(s.get("out_of_order", 0) + s.get("duplicates", 0)),
                      *_offset_cells(summary.time_offsets.get(sensor)))
    table.caption = FUSE_TABLE_NOTE
    table.caption_justify = "left"
    return table


# what the columns are, under the table (a user's first question about `n/f/a/w` and `est ms`)
FUSE_TABLE_NOTE = (
    "bodies: bodies fused; interp: frames interpolated to the output instants; dropped n/f/a/w: "
    "bodies dropped as nearer than --min-distance / farther than --max-range / outside "
    "--area / with every joint NONE; bad ts: frames dropped, their timestamp going back or "
    "repeated; offset ms: the time offset used; est ms: the offset the people's motion gives "
    "(- the reference, ? cannot tell)")


def register(app: typer.Typer) -> None:
    @app.command("fuse", cls=KinfuseCommand)
    def fuse(
        streams: list[Path] = typer.Argument(
            None, metavar="STREAM", show_default=False, help="Body streams (.bodies.jsonl, offline_processor .json, NTU .skeleton, capture "
                      ".mcap with all its sensors), or a session directory (its body streams); "
                      "'-' reads a body stream JSONL from stdin."),
        extrinsics: Path = typer.Option(..., "--extrinsics", "-e", metavar="FILE",
                                        help="Sensor poses (from `kinfuse calibrate`)."),
        output: str = typer.Option("-", "--output", "-o", metavar="FILE",
                                   help="fused.jsonl, fused.mcap (Foxglove), or - for JSONL on stdout."),
        matcher: str = typer.Option(None, "--matcher", metavar="NAME",
                                    help="tracked (persistent people, default) or paper (the four "
                                    "steps of the paper).", rich_help_panel=PIPELINE_PANEL),
        paper_exact: bool = typer.Option(False, "--paper-exact", help="The paper's method as "
                                         "written (implies --matcher paper): no flip repair, no "
                                         "facing check, isolated people included, a plain "
                                         "confidence-weighted mean.",
                                         rich_help_panel=PIPELINE_PANEL),
        rate: float = typer.Option(None, "--rate", metavar="HZ", help="Output rate in Hz (default: one frame per "
                                   "frame of the reference sensor).", rich_help_panel=PIPELINE_PANEL),
        reference: str = typer.Option(None, "--reference", metavar="SENSOR", help="Sensor whose frames clock the "
                                      "output (default: the first stream).",
                                      rich_help_panel=PIPELINE_PANEL),
        time_offset: list[str] = typer.Option([], "--time-offset", metavar="SENSOR=USEC",
                                              help="Add USEC to a sensor's timestamps (overrides "
                                              "its stream header); SENSOR=auto or auto: the "
                                              "offset the people's motion gives; repeatable.",
                                              rich_help_panel=PIPELINE_PANEL),
        max_gap: float = typer.Option(50.0, "--max-gap", metavar="MS", help="Longest gap between "
                                      "two frames of a sensor to interpolate across.",
                                      rich_help_panel=PIPELINE_PANEL),
        max_jump: float = typer.Option(60.0, "--max-jump", metavar="S", help="A frame more than "
                                       "this after the one before is a clock jump: dropped and "
                                       "counted.", rich_help_panel=PIPELINE_PANEL),
        lookahead: float = typer.Option(None, "--lookahead", metavar="S", help="Tracked: hold "
                                        "output frames S seconds for later evidence about a "
                                        "newcomer's left and right (default 3; 0 with "
                                        "--follow: every frame at once).",
                                        rich_help_panel=PIPELINE_PANEL),
        isolated: str = typer.Option(None, "--isolated", metavar="MODE", help="People seen by one "
                                     "sensor only: include at once, confirm over a few frames "
                                     "first (default), or drop.", rich_help_panel=PIPELINE_PANEL),
        weights: str = typer.Option(None, "--weights", metavar="N,L,M,H", help="Merge weights per "
                                    "confidence level (default 0,0.25,0.5,1).",
                                    rich_help_panel=PIPELINE_PANEL),
        area: Path = typer.Option(None, "--area", metavar="FILE", help='Tracking area on the floor: {"polygon_mm": '
                                  '\\[\\[x, y], ...]} in world mm.', rich_help_panel=FILTER_PANEL),
        min_distance: float = typer.Option(500.0, "--min-distance", metavar="MM",
                                           help="Drop bodies closer than this to their sensor.",
                                           rich_help_panel=FILTER_PANEL),
        max_range: float = typer.Option(6000.0, "--max-range", metavar="MM",
                                        help="Drop bodies farther than this from their sensor "
                                        "(0: no limit).", rich_help_panel=FILTER_PANEL),
        follow: bool = typer.Option(False, "--follow", help="Keep reading body stream files "
                                    "that are still being written (a recording's NAME.partial "
                                    "too, until the session ends)."),
        follow_timeout: float = typer.Option(10.0, "--follow-timeout", metavar="S",
                                             help="How long --follow waits for a stream's "
                                             "next line (or for the file to appear) before "
                                             "ending it with a warning, and a FIFO for its "
                                             "writer; inf: no limit."),
        with_inputs: bool = typer.Option(False, "--with-inputs", help="MCAP only: also write "
                                         "every sensor's own bodies in the world frame."),
        subscribe: str = typer.Option(None, "--subscribe", metavar="RIG", help="Fuse the live "
                                      "rig RIG (kinfuse/RIG/*/bodies over Zenoh, from `kinfuse "
                                      "record --publish` or `kinfuse publish`) instead of files.",
                                      rich_help_panel=LIVE_PANEL),
        seconds: float = typer.Option(None, "--seconds", metavar="S", help="Live: stop S seconds "
                                      "after the first fused instant (default: until Ctrl-C).",
                                      rich_help_panel=LIVE_PANEL),
        max_wait_ms: float = typer.Option(50.0, "--max-wait-ms", metavar="MS", help="Live: fuse "
                                          "an instant this long after its first frame arrived "
                                          "even if a sensor has not reported it yet.",
                                          rich_help_panel=LIVE_PANEL),
        foxglove: str = typer.Option(None, "--foxglove", metavar="[HOST:]PORT", help="Live: "
                                     "also serve the fused scene to Foxglove (Open connection > "
                                     "Foxglove WebSocket), on 127.0.0.1 unless HOST is given.",
                                     rich_help_panel=LIVE_PANEL),
        publish_fused: bool = typer.Option(False, "--publish-fused", help="Live: also publish "
                                           "every fused frame on kinfuse/RIG/fused.",
                                           rich_help_panel=LIVE_PANEL),
        stats: Path = typer.Option(None, "--stats", metavar="FILE", help="Live: write the "
                                   "run's figures (per sensor counts, offsets, latencies) to "
                                   "FILE as JSON.", rich_help_panel=LIVE_PANEL),
        listen: list[str] = listen_option(),
        connect: list[str] = connect_option(),
        osc: str = typer.Option(None, "--osc", metavar="HOST:PORT", help="Also send every "
                                "fused frame as an OSC bundle over UDP (TouchDesigner, Max, "
                                "Unity, Unreal).", rich_help_panel=BRIDGE_PANEL),
        osc_units: str = typer.Option(None, "--osc-units", metavar="UNIT", help="mm (default) "
                                      "or m.", rich_help_panel=BRIDGE_PANEL),
        lsl: str = typer.Option(None, "--lsl", metavar="NAME", help="Also stream the fused "
                                "people on the lab streaming layer (a Mocap stream NAME and "
                                "markers NAME-events, for LabRecorder).",
                                rich_help_panel=BRIDGE_PANEL),
        lsl_slots: int = typer.Option(None, "--lsl-slots", metavar="N", help="People the LSL "
                                      "stream has room for (default 4).",
                                      rich_help_panel=BRIDGE_PANEL),
        speed: float = typer.Option(None, "--speed", metavar="X", help="Files with a bridge: "
                                    "send frames at their timestamps, X times as fast (default "
                                    "1; 0: as fast as possible).", rich_help_panel=BRIDGE_PANEL),
        surfaces: Path = typer.Option(None, "--surfaces", metavar="FILE", help="surfaces.json: "
                                      "add pointing, looking, touching, distance_mm and zone "
                                      "to every fused body.", rich_help_panel=SURFACES_PANEL),
        events: str = typer.Option(None, "--events", metavar="FILE", help="With --surfaces: "
                                   "the events (pointing_start, touch, dwell, zone_entered...) "
                                   "as JSONL.", rich_help_panel=SURFACES_PANEL),
        zones: str = typer.Option(None, "--zones", metavar="MM,MM,MM", help="With --surfaces: "
                                  "the intimate/personal/social borders (default Hall's "
                                  "450,1200,3600).", rich_help_panel=SURFACES_PANEL),
    ):
        """Match and merge the skeletons of every sensor into one list of people per instant.

        Fused JSONL (a header line, then one frame per line) goes to stdout by default. An
        .mcap output opens in Foxglove: people in 3D, sensor poses, optionally the inputs.

        \b
        Examples (out/extrinsics.json from the first example of `kinfuse calibrate`):
          kinfuse fuse sample_data/*.jsonl -e out/extrinsics.json | jq -c .bodies
          kinfuse fuse sample_data -e out/extrinsics.json -o out/fused.jsonl
          kinfuse fuse sample_data -e out/extrinsics.json -o out/fused.mcap
          kinfuse fuse --subscribe lab -e extrinsics.json # needs a running publisher
        """
        from kinfuse.cli import signals

        names = [str(s) for s in streams or []]
        check_paths({"-o": output, "--events": events, "--stats": stats},
                    [*names, *(f"{n}.partial" for n in names if follow), extrinsics, area,
                     surfaces], reads_stdin="-" in names)  # before any work, live or files
        bridge_options = _bridge_options(osc, osc_units, lsl, lsl_slots, speed, extrinsics)
        annotate = _surfaces_hook(surfaces, events, zones, output)
        if subscribe is not None:
            return _fuse_live(subscribe, streams, extrinsics, output, matcher, paper_exact, area,
                              min_distance, max_range, isolated, weights, seconds, max_wait_ms,
                              publish_fused, listen, connect, stats, foxglove, annotate,
                              given={"--rate": rate, "--reference": reference,
                                     "--time-offset": time_offset or None,
                                     "--follow": follow or None,
                                     "--lookahead": lookahead,
                                     "--with-inputs": with_inputs or None,
                                     "--speed": speed},
                              bridge_options=bridge_options)
        for flag, value in (("--seconds", seconds), ("--publish-fused", publish_fused or None),
                            ("--stats", stats), ("--foxglove", foxglove),
                            ("--listen", listen or None), ("--connect", connect or None)):
            if value is not None:
                raise UsageError(f"{flag} is for a live rig (--subscribe RIG)")
        if not streams:
            raise UsageError("give body streams to fuse (or --subscribe RIG for a live rig)")
        from kinfuse.fuse import fuse_streams

        if with_inputs and not output.lower().endswith(".mcap"):
            raise UsageError("--with-inputs needs an .mcap output")
        with console.progress("fusing", unit="bytes") as update, signals.cooperative() as stop:
            bridges = _open_bridges(bridge_options, rate=rate, stop=stop, live=False)
            summary = fuse_streams(
                [str(s) for s in streams], extrinsics, output,
                matcher=matcher or ("paper" if paper_exact else "tracked"), rate_hz=rate,
                area=area, min_distance_mm=min_distance, max_range_mm=max_range or None,
                isolated=isolated, time_offsets=_parse_offsets(time_offset), follow=follow,
                follow_timeout_s=follow_timeout,
                with_inputs=with_inputs, weights=_parse_weights(weights), progress=update,
                reference=reference, max_gap_ms=max_gap, max_jump_s=max_jump, stop=stop,
                paper_exact=paper_exact, lookahead_s=lookahead,
                sink_factory=None if bridges is None else bridges.open, annotate=annotate)
        for w in summary.warnings:
            console.warn(w)
        if not console.state["quiet"]:
            console.console.print(_summary_table(summary))
        _report_bridges(bridges)
        if output != "-":
            console.info(f"wrote {output}")
            if output.lower().endswith(".mcap"):
                console.info("open it in Foxglove (File > Open local file) and add a 3D panel "
                             "showing /fused/scene")
        if summary.interrupted or signals.requested():
            signum = signals.state.signum
            console.error(f"interrupted ({signals.name(signum)}) after {summary.frames} frames; "
                          f"{'stdout' if output == '-' else output} holds them, complete")
            raise typer.Exit(signals.exit_code(signum))


def _surfaces_hook(surfaces, events, zones, output):
    """--surfaces/--events/--zones as the hook fuse hands its writer to (None without)."""
    if surfaces is None:
        for flag, value in (("--events", events), ("--zones", zones)):
            if value is not None:
                raise UsageError(f"{flag} needs --surfaces FILE")
        return None
    from kinfuse.surfaces.annotate import SurfacesHook
    from kinfuse.surfaces.fields import FieldOptions

    if events == "-" and output == "-":
        raise UsageError("--events - and the fused output both on stdout: give one a file")
    options = FieldOptions()
    if zones is not None:
        try:
            z = tuple(float(x) for x in zones.split(","))
        except ValueError:
            z = ()
        options = FieldOptions(zones_mm=z)
    if events is not None and events != "-":
        from kinfuse.io.output import check_target

        check_target(events)  # a path that cannot be written fails before any fusing
    return SurfacesHook(str(surfaces), events, options)


def _ms(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def _live_table(summary) -> Table:
    """Per sensor of a live run: frames received, fused, late, missed (an instant fused while
    it was waited for and had not reported), dropped (warm-up after a (re)start, bad messages,
    no header yet, a second publisher...), restarts, clock offset to the anchor sensor from
    arrival times and what the people's motion says it is (`*`: applied, more than a frame
    off), and the latency from its frames being sent to their fused line being written."""
    lat = summary.latency_ms()
    table = Table(box=box.SIMPLE_HEAD, padding=(0, 1), title_justify="left",
                  title=f"fused {summary.frames} instants live from rig {escape(summary.rig)} "
                        f"({summary.wall_s:.1f} s), "
                        f"{console.plural(summary.people, 'person', 'people')}; latency p50 "
                        f"{_ms(lat['p50'])} ms, p99 {_ms(lat['p99'])} ms (p50, p99: per sensor, "
                        "ms from sent to written)")
    for name in ("sensor", "recv", "fused", "late", "miss", "drop", "rst", "off ms", "p50",
                 "p99"):
        table.add_column(name, justify="left" if name == "sensor" else "right",
                         style="bold cyan" if name == "sensor" else None)
    counted = {"received", "used", "late", "missed", "restarts", "vanished", "clock_jumps",
               "bodies_used", "motion_corrections", "corrections_undone"}
    for sensor, s in summary.sensors.items():
        dropped = sum(v for k, v in s.items() if isinstance(v, int) and k not in counted
                      and k != "offset_usec")
        off = s.get("offset_usec")
        table.add_row(escape(sensor), str(s.get("received", 0)), str(s.get("used", 0)),
                      str(s.get("late", 0)), str(s.get("missed", 0)), str(dropped),
                      str(s.get("restarts", 0)), "-" if off is None else f"{off / 1000:+.1f}",
                      _ms(s["latency_ms"]["p50"]), _ms(s["latency_ms"]["p99"]))
    by_motion = []
    for sensor, s in summary.sensors.items():
        m = s.get("motion") or {}
        if m.get("offset_usec") is not None:
            applied = m.get("applied_usec") or 0
            by_motion.append(f"{escape(sensor)} {m['offset_usec'] / 1000:+.1f} ms"
                             + (f" (applied: {applied / 1000:+.1f}"
                                + (", its device clock" if m.get("mapping") == "device" else "")
                                + ")" if applied else ""))
    if by_motion:  # off ms is from arrival times; the people's motion has no pipeline bias
        table.caption = "off ms by the people's motion: " + ", ".join(by_motion)
        table.caption_justify = "left"
    return table


def _bridge_options(osc, osc_units, lsl, lsl_slots, speed, extrinsics) -> dict | None:
    """The bridge options checked against each other (UsageError); None without a bridge."""
    if osc is None and lsl is None:
        for flag, value in (("--speed", speed), ("--osc-units", osc_units),
                            ("--lsl-slots", lsl_slots)):
            if value is not None:
                raise UsageError(f"{flag} is for the bridges: give --osc HOST:PORT or --lsl NAME")
        return None
    if osc_units is not None and osc is None:
        raise UsageError("--osc-units is for --osc")
    if lsl_slots is not None and lsl is None:
        raise UsageError("--lsl-slots is for --lsl")
    return {"osc": osc, "osc_units": osc_units or "mm", "lsl": lsl, "lsl_slots": lsl_slots or 4,
            "speed": speed, "extrinsics": extrinsics}


def _open_bridges(options: dict | None, rate, stop, live: bool):
    """The Bridges (kinfuse.bridges.sinks) for these options, checked at once; None without."""
    if options is None:
        return None
    from kinfuse.bridges.sinks import Bridges

    up = None
    if options["osc"] is not None:  # the facing direction needs the world's up, when it has one
        from kinfuse.fuse.up import up_from_world
        from kinfuse.io.extrinsics import read_extrinsics

        up = up_from_world(read_extrinsics(options["extrinsics"]).world)
    speed = options["speed"]
    return Bridges(osc=options["osc"], osc_units=options["osc_units"], lsl=options["lsl"],
                   lsl_slots=options["lsl_slots"], rate_hz=rate, up=up,
                   speed=None if live else (1.0 if speed is None else speed),
                   wall_clock=live, stop=stop, warn=console.warn)


def _report_bridges(bridges) -> None:
    if bridges is None:
        return
    for line in bridges.report():
        console.info(line)


def _fuse_live(rig, streams, extrinsics, output, matcher, paper_exact, area, min_distance,
               max_range, isolated, weights, seconds, max_wait_ms, publish_fused, listen,
               connect, stats, foxglove, annotate, given, bridge_options=None):
    from kinfuse.cli import signals
    from kinfuse.fuse.live import fuse_live

    if streams:
        raise UsageError("--subscribe fuses a live rig: give no body streams with it")
    for flag, value in given.items():
        if value is not None:
            raise UsageError(f"{flag} is for body stream files, not a live rig (--subscribe)")
    factories = []
    if foxglove is not None:
        from kinfuse.live.foxglove_live import FoxgloveLive, parse_address

        host, port = parse_address(foxglove)

        def foxglove_factory(sensor_to_world, joint_set):
            server = FoxgloveLive(host, port, sensor_to_world, joint_set)
            console.info(f"Foxglove: open connection {server.url} (3D panel: /fused/scene)")
            return server

        factories.append(foxglove_factory)
    with console.progress("fusing live") as update, signals.cooperative() as stop:
        bridges = _open_bridges(bridge_options, rate=None, stop=stop, live=True)
        if bridges is not None:
            factories.append(bridges.open)
        sink_factory = None
        if len(factories) == 1:
            sink_factory = factories[0]
        elif factories:
            from kinfuse.io.sink import FanOut

            def sink_factory(sensor_to_world, joint_set):
                return FanOut([f(sensor_to_world, joint_set) for f in factories])
        summary = fuse_live(rig, extrinsics, output,
                            matcher=matcher or ("paper" if paper_exact else "tracked"),
                            listen=listen, connect=connect, max_wait_ms=max_wait_ms,
                            seconds=seconds, publish_fused=publish_fused, area=area,
                            min_distance_mm=min_distance, max_range_mm=max_range or None,
                            isolated=isolated, weights=_parse_weights(weights),
                            paper_exact=paper_exact, stop=stop, progress=update,
                            stats=None if stats is None else str(stats),
                            sink_factory=sink_factory, annotate=annotate)
    for w in summary.warnings:
        console.warn(w)
    if not console.state["quiet"]:
        console.console.print(_live_table(summary))
    _report_bridges(bridges)
    if output != "-" and summary.written:
        console.info(f"wrote {output}")
    if summary.interrupted or signals.requested():
        # Ctrl-C is how a live fuse without --seconds ends: a summary, not an error (exit 130
        # says how it ended); only a file that was written is named
        signum = signals.state.signum
        where = ("on stdout" if output == "-" else f"in {output}, complete" if summary.written
                 else f"{output} not written: no sensor's header came")
        console.info(f"stopped by {signals.name(signum)} after {summary.frames} instants "
                     f"({where})")
        raise typer.Exit(signals.exit_code(signum))
