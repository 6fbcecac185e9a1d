"""`kinfuse record`: live Azure Kinects, MKV playback or the simulated rig -> a session directory."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from types import SimpleNamespace

import typer
from rich import box
from rich.live import Live
from rich.markup import escape
from rich.table import Table

from kinfuse.cli import console
from kinfuse.cli.helptext import KinfuseCommand
from kinfuse.cli.live_options import connect_option, listen_option
from kinfuse.cli.paths import check_paths
from kinfuse.errors import UsageError

DEVICES = ("k4a", "playback", "sim")
LIVE_PANEL = "Live devices (--device k4a)"
PLAYBACK_PANEL = "Playback (--device playback)"
TRACKING_PANEL = "Body tracking (live and playback)"
SIM_PANEL = "Simulated rig (--device sim)"
LIVE_RIG_PANEL = "Live rig (--publish)"


def _stats_table(stats: dict, roles: dict, title: str | None = None, final: bool = False) -> Table:
    """Per sensor: sync role, fps, frames written and dropped, bodies (now / distinct ids while
    recording, distinct ids at the end), body frames, seconds of device time, MB on disk."""
    # one space between columns, none at the edges: 9 columns fit 80 even with 12-digit serials
    table = Table(title=escape(str(title)), title_justify="left", box=box.SIMPLE_HEAD,
                  padding=(0, 1), collapse_padding=True, pad_edge=False)
    for name, justify in (("sensor", "left"), ("sync", "left"), ("fps", "right"), ("frames", "right"),
                          ("drop", "right"), ("bodies", "right"), ("body fr", "right"),
                          ("s", "right"), ("MB", "right")):
        table.add_column(name, justify=justify, no_wrap=True,
                         style="bold cyan" if name == "sensor" else None)
    for sid, s in stats.items():
        get = s.get if isinstance(s, dict) else lambda k, s=s: getattr(s, k)
        seen = get("bodies_seen") if final else f"{get('bodies')} / {len(get('body_ids'))}"
        tracked = get("body_tracking")
        mkv = get("mkv_bytes") or 0
        body = get("bodies_bytes") or 0
        duration = get("duration_s")
        fps = capture_fps(get("frames"), get("body_frames"), duration)
        table.add_row(
            sid, roles.get(sid, ""), "-" if fps is None else f"{fps:.1f}", str(get("frames")),
            str(get("dropped")), str(seen) if tracked else "off",
            str(get("body_frames")) if tracked else "-",
            f"{duration:.1f}", f"{(mkv + body) / 1e6:.1f}")
    return table


def capture_fps(frames: int, body_frames: int, duration_s: float) -> float | None:
    """The sensor's capture rate in device time, the same while recording and at the end: the
    frames of its busier stream (depth captures or body frames: depth may be kept once a second,
    or not at all) over the time they span, as `kinfuse inspect` counts it (6 frames 1 s apart
    are 1 fps). None before two frames."""
    n = max(frames, body_frames)
    return (n - 1) / duration_s if n >= 2 and duration_s > 0 else None


def time_left(done_s: float, total_s: float, elapsed_s: float) -> str:
    """`5.0/20.0 s, 0:12 left` (device time recorded of all there is, the wall-clock time the
    rest takes at the pace so far); `5.0 s` when there is no end but Ctrl-C."""
    if total_s == float("inf"):
        return f"{done_s:.1f} s"
    text = f"{done_s:.1f}/{total_s:.1f} s"
    if done_s > 0 and elapsed_s > 0:
        left = max(0.0, (total_s - done_s) * elapsed_s / done_s)
        text += f", {int(left // 60)}:{int(left % 60):02d} left"
    return text


def _role(mode: str, delay_usec: int) -> str:
    return f"sub +{delay_usec}us" if mode == "SUBORDINATE" else mode.lower()


class _Signals:
    """SIGINT/SIGTERM/SIGHUP stop the recorder, which finishes its files (the first signal only
    sets `event`: kinfuse.cli.signals.cooperative); a second one raises Interrupted (the
    recorder still closes what it can), and the command ends within 2 s whatever it is doing."""

    def __enter__(self):
        from kinfuse.cli import signals

        self._block = signals.cooperative("stopping, finishing the files (Ctrl-C again to abort)")
        self.event = SimpleNamespace(is_set=self._block.__enter__())  # the signal state's flag
        return self

    def __exit__(self, *exc):
        return self._block.__exit__(*exc)


def _parse_devices(text: str | None) -> list[int] | None:
    if not text:
        return None
    try:
        return [int(x) for x in text.replace(" ", "").split(",") if x != ""]
    except ValueError:
        raise UsageError(f"--devices {text!r}: expected device indices like 0,2") from None


def _backend(device, devices, recordings, scene, seed, sensors, people, seconds, depth_mode,
             color, color_format, fps, no_sync, master, sync_delay, body_tracking, processing_mode,
             no_depth, depth_fps, no_ir, depth_from, clock_offsets=None, realism=None):
    if device == "k4a":
        from kinfuse.record.k4a import K4aBackend

        return K4aBackend(devices=_parse_devices(devices), depth_mode=depth_mode or "NFOV_UNBINNED",
                          color_resolution=color, color_format=color_format, fps=fps or 30,
                          sync="off" if no_sync else "auto", master=master,
                          sync_delay_step_usec=sync_delay, body_tracking=body_tracking,
                          processing_mode=processing_mode)
    if device == "playback":
        from kinfuse.record.playback import PlaybackBackend

        if not recordings:
            raise UsageError("--device playback needs recordings: --from FILE.mkv (repeatable)")
        return PlaybackBackend(recordings, body_tracking=body_tracking, processing_mode=processing_mode)
    from kinfuse.record.sim import SimBackend

    return SimBackend(scene=scene or "paper", seed=seed, sensors=sensors, people=people,
                      seconds=seconds, depth=not no_depth, depth_fps=depth_fps, ir=not no_ir,
                      depth_from_s=depth_from, clock_offsets=clock_offsets,
                      tracking=realism, depth_model=realism)


def _parse_clock_offsets(items: list[str]) -> dict[str, int]:
    """--clock-offset SENSOR=USEC (repeatable) -> {sensor: usec}."""
    offsets = {}
    for item in items:
        sensor, sep, value = item.partition("=")
        try:
            offsets[sensor.strip()] = int(value)
        except ValueError:
            sep = ""
        if not sep or not sensor.strip():
            raise UsageError(f"--clock-offset {item!r}: expected SENSOR=USEC, e.g. sensor1=200000")
    return offsets


def register(app: typer.Typer) -> None:
    @app.command("record", cls=KinfuseCommand)
    def record_cmd(
        out: str = typer.Option(None, "--out", "-o", metavar="DIR",
                                help="Session directory to create (not with --no-files)."),
        seconds: float = typer.Option(None, "--seconds", "-s", min=0.0, metavar="SEC",
                                      help="Stop after this many seconds of device time (default: "
                                      "until Ctrl-C, the end of the recordings, or the scene's "
                                      "length)."),
        device: str = typer.Option(None, "--device", "-d", metavar="NAME",
                                   help="k4a (live), playback or sim. Default: playback with "
                                   "--from, sim with --scene, else k4a."),
        force: bool = typer.Option(False, "--force", help="Replace an existing session in --out."),
        mcap: bool = typer.Option(False, "--mcap", help="Also write session.mcap: every sensor's "
                                  "bodies, factory calibration and depth in one file that "
                                  "Foxglove opens, dated by the session's start."),
        recordings: list[Path] = typer.Argument(None, show_default=False, metavar="FILE.mkv",
                                                help="More recordings to replay (like --from)."),
        from_: list[Path] = typer.Option([], "--from", metavar="FILE.mkv",
                                         help="An MKV recording to replay; repeatable.",
                                         rich_help_panel=PLAYBACK_PANEL),
        no_body_tracking: bool = typer.Option(False, "--no-body-tracking",
                                              help="Do not track bodies, even when the Azure "
                                              "Kinect Body Tracking SDK is installed (it runs "
                                              "live and on playback when it is).",
                                              rich_help_panel=TRACKING_PANEL),
        processing_mode: str = typer.Option("gpu", "--processing-mode", metavar="MODE",
                                            help="Body tracking on gpu, cuda, tensorrt, directml "
                                            "or cpu.", rich_help_panel=TRACKING_PANEL),
        devices: str = typer.Option(None, "--devices", metavar="LIST",
                                    help="Device indices to record, e.g. 0,2 (default: all "
                                    "connected).", rich_help_panel=LIVE_PANEL),
        depth_mode: str = typer.Option(None, "--depth-mode", metavar="MODE",
                                       help="NFOV_UNBINNED (default), NFOV_2X2BINNED, "
                                       "WFOV_2X2BINNED, WFOV_UNBINNED, PASSIVE_IR, OFF.",
                                       rich_help_panel=LIVE_PANEL),
        color: str = typer.Option("OFF", "--color", metavar="RES",
                                  help="Colour resolution: OFF, 720P, 1080P, 1440P, 1536P, 2160P, "
                                  "3072P.", rich_help_panel=LIVE_PANEL),
        color_format: str = typer.Option("MJPG", "--color-format", metavar="FMT",
                                         help="MJPG, BGRA32, NV12 or YUY2.",
                                         rich_help_panel=LIVE_PANEL),
        fps: int = typer.Option(None, "--fps", metavar="N", help="5, 15 or 30 (default 30).",
                                rich_help_panel=LIVE_PANEL),
        no_sync: bool = typer.Option(False, "--no-sync", help="Record every device standalone, "
                                     "ignoring sync cables.", rich_help_panel=LIVE_PANEL),
        master: int = typer.Option(None, "--master", metavar="N",
                                   help="Device index of the sync master, for hardware that does "
                                   "not report its sync jacks (the others become subordinates).",
                                   rich_help_panel=LIVE_PANEL),
        sync_delay: int = typer.Option(160, "--sync-delay", metavar="USEC",
                                       help="Subordinate delay step (a multiple of 160).",
                                       rich_help_panel=LIVE_PANEL),
        scene: str = typer.Option(None, "--scene", metavar="NAME",
                                  help="paper (2 sensors, calibration objects, 1 person; "
                                  "sample_data is --people 2), crowd, "
                                  "facing, room4, walk, exercise (1 person exercising in place), "
                                  "standing, exercise2 (+ a bystander seen by sensor0 only), "
                                  "stepback.", rich_help_panel=SIM_PANEL),
        seed: int = typer.Option(0, "--seed", min=0, metavar="N",  # numpy seeds are >= 0
                                 help="Random seed; a seed gives identical files.",
                                 rich_help_panel=SIM_PANEL),
        sensors: int = typer.Option(None, "--sensors", min=1, metavar="N",
                                    help="Number of virtual sensors.", rich_help_panel=SIM_PANEL),
        people: int = typer.Option(None, "--people", min=0, metavar="N",
                                   help="Number of people walking.", rich_help_panel=SIM_PANEL),
        no_depth: bool = typer.Option(False, "--no-depth", help="Body streams only, no depth "
                                      "rendering (fast).", rich_help_panel=SIM_PANEL),
        depth_fps: float = typer.Option(2.0, "--depth-fps", metavar="HZ",
                                        help="Depth frames rendered per second.",
                                        rich_help_panel=SIM_PANEL),
        depth_from: float = typer.Option(0.0, "--depth-from", min=0.0, metavar="SEC",
                                         help="Render depth only from this many seconds in "
                                         "(keeps sessions small).", rich_help_panel=SIM_PANEL),
        no_ir: bool = typer.Option(False, "--no-ir", help="No IR track (halves the MKV size).",
                                   rich_help_panel=SIM_PANEL),
        clock_offset: list[str] = typer.Option([], "--clock-offset", metavar="SENSOR=USEC",
                                               help="Shift that sensor's device timestamps by "
                                               "USEC without the files saying so (unsynchronised "
                                               "clocks); truth/ keeps the true alignment. "
                                               "Repeatable.", rich_help_panel=SIM_PANEL),
        realism: str | None = typer.Option(None, "--realism", metavar="MODEL",
                                           help="Error models of body tracking and depth: basic "
                                           "or realistic (whole-track flips, ghosts, id swaps "
                                           "and restarts, orientation bias; multipath and "
                                           "flying pixels). Default: the scene's.",
                                           rich_help_panel=SIM_PANEL),
        publish: str = typer.Option(None, "--publish", metavar="RIG", help="Also publish every "
                                    "sensor's body frames as they are tracked, as the live rig "
                                    "RIG (kinfuse/RIG/<sensor>/bodies over Zenoh) for `kinfuse "
                                    "fuse --subscribe RIG`. Simulated and played-back frames go "
                                    "out at their real pace.", rich_help_panel=LIVE_RIG_PANEL),
        no_files: bool = typer.Option(False, "--no-files", help="With --publish: publish only, "
                                      "write no session.", rich_help_panel=LIVE_RIG_PANEL),
        listen: list[str] = listen_option(),
        connect: list[str] = connect_option(),
    ):
        """Record a session: per sensor an MKV and a body stream, plus session.json.

        Ctrl-C (or SIGTERM) stops cleanly: every file is finished and kept. Simulated sessions
        also get ground truth in truth/.

        \b
        Examples:
          kinfuse record --scene paper -s 5 --no-depth -o out/sim_session # simulated
          kinfuse record --scene crowd -s 3 --no-depth --mcap -o out/crowd
          kinfuse record -o out/replay sample_data/sensor*.mkv  # replayed
          kinfuse record -o out/session -s 60       # needs a Kinect (all connected)
          kinfuse record -o out/live --publish lab  # needs a Kinect (all connected)
        """
        if no_files and publish is None:
            raise UsageError("--no-files records nothing: it goes with --publish RIG")
        if (listen or connect) and publish is None:
            raise UsageError("--listen / --connect are for --publish RIG")
        if out is not None and not out.strip():  # Path("") is ".": the working directory
            raise UsageError("--out is empty: give the session directory to create")
        if out is None and not no_files:
            raise UsageError("give the session directory: -o DIR (or --publish RIG --no-files)")
        if out is not None and no_files:
            raise UsageError("--no-files writes no session: drop -o")
        if mcap and no_files:
            raise UsageError("--mcap writes session.mcap into the session: not with --no-files")
        out = Path(out) if out is not None else None

        for name, value in (("--seconds", seconds), ("--depth-fps", depth_fps),
                            ("--depth-from", depth_from)):
            if value is not None and not 0 <= value <= 1e7:  # NaN and infinity fail this
                raise UsageError(f"{name} must be a number from 0 to 1e7, got {value}")
        recordings = list(from_) + list(recordings or [])
        check_paths({"-o": out}, recordings, directory_output="-o")
        from kinfuse.record.session import record_session

        if device is None:
            device = "playback" if recordings else ("sim" if scene else "k4a")
        device = device.lower()
        if device not in DEVICES:
            raise UsageError(f"--device {device!r}: one of {', '.join(DEVICES)}")
        if recordings and device != "playback":
            raise UsageError("recordings to replay need --device playback")
        if device != "k4a":  # a simulated or replayed rig has its own modes: never ignore these
            for flag, value in (("--devices", devices), ("--fps", fps),
                                ("--depth-mode", depth_mode), ("--color", color != "OFF" or None),
                                ("--color-format", color_format != "MJPG" or None),
                                ("--no-sync", no_sync or None), ("--master", master),
                                ("--sync-delay", sync_delay != 160 or None)):
                if value is not None:
                    rig = ("--device sim records its --sensors at 30 fps" if device == "sim"
                           else "--device playback replays each recording as it was made")
                    raise UsageError(f"{flag} is for live devices (--device k4a): {rig}")
        if clock_offset and device != "sim":
            raise UsageError("--clock-offset is for the simulated rig (--device sim)")
        if realism is not None and (device != "sim" or realism not in ("basic", "realistic")):
            raise UsageError("--realism is basic or realistic, for the simulated rig (--device sim)")
        backend = _backend(device, devices, recordings, scene, seed, sensors, people, seconds,
                           depth_mode, color, color_format, fps, no_sync, master, sync_delay,
                           not no_body_tracking, processing_mode, no_depth, depth_fps, no_ir,
                           depth_from, _parse_clock_offsets(clock_offset), realism)
        show = console.console.is_terminal and not console.state["quiet"]
        roles: dict[str, str] = {}
        live = Live(console=console.console, refresh_per_second=4, transient=True) if show else None

        started = time.monotonic()

        def monitor(stats):
            if live is not None:
                if not roles:
                    roles.update({s.id: _role(s.wired_sync_mode, s.subordinate_delay_usec)
                                  for s in backend.sensors})
                where = f"recording {out}" if out is not None else f"publishing rig {publish}"
                done = max((s.duration_s for s in stats.values()), default=0.0)
                total = min(t for t in (seconds, backend.length_s, float("inf")) if t)
                live.update(_stats_table(stats, roles, f"{where}  "
                                         f"{time_left(done, total, time.monotonic() - started)}"
                                         "  (Ctrl-C to stop)"))

        with _Signals() as signals, contextlib.ExitStack() as stack:
            rig = None
            if publish is not None:
                from kinfuse.record.publish import LIVE_BACKENDS, RigPublisher, stream_rig

                if not no_files:
                    rig = stack.enter_context(RigPublisher(
                        publish, listen, connect, paced=backend.name not in LIVE_BACKENDS))
            if live is not None:
                live.start()
            try:
                if no_files:
                    summary = stream_rig(backend, publish, seconds=seconds, listen=listen,
                                         connect=connect, stop=signals.event.is_set,
                                         monitor=monitor)
                else:
                    summary = record_session(backend, out, seconds=seconds, force=force,
                                             stop=signals.event.is_set, monitor=monitor,
                                             publish=rig, mcap=mcap)
            finally:
                if live is not None:
                    live.stop()
        roles = {sid: _role(s["wired_sync_mode"], s["subordinate_delay_usec"])
                 for sid, s in summary.sensors.items()}
        title = (f"session {summary.session_dir}" if summary.session_dir is not None
                 else f"published rig {publish}")
        if not console.state["quiet"]:
            console.out.print(_stats_table(summary.sensors, roles, title, final=True))
        for note in summary.notes:
            console.warn(note)
        if rig is not None and rig.unheard_note():
            console.warn(rig.unheard_note())
        if summary.truth:
            console.info(f"ground truth: {', '.join(str(v) for v in summary.truth.values())}")
        if summary.interrupted:
            console.info("stopped by signal; everything recorded until then is kept")
