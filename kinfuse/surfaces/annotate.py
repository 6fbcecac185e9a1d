"""The one hook into fuse's output path: a fused writer wrapped so that every frame's bodies
carry the surfaces fields, and the events go to their own JSONL.

kinfuse.fuse does not import this package: the CLI builds a `SurfacesHook` and hands it to
fuse_streams / fuse_live, whose `open_writer` merges `hook.header` into the fused header and
wraps the writer it opens with `hook.wrap(...)`. The wrapper has the writer interface (write,
flush, commit, abandon, out), so it runs wherever the writer runs (files: in the writing
process, beside the fusing one; live: in the fuser), and `commit()` returns its warnings.
"""

from __future__ import annotations

import dataclasses

from kinfuse.errors import UsageError
from kinfuse.surfaces.events import EventsWriter
from kinfuse.surfaces.fields import FieldOptions, SurfaceFields
from kinfuse.surfaces.model import (
    Surface,
    check_against_sensors,
    read_pointing_offset,
    read_surfaces,
    surfaces_doc,
)

BATCH = 32


class SurfacesHook:
    """--surfaces FILE (and --events FILE.jsonl) for one fuse run."""

    def __init__(self, surfaces: str | dict[str, Surface], events_path=None,
                 options: FieldOptions | None = None):
        self.surfaces = read_surfaces(surfaces) if not isinstance(surfaces, dict) else surfaces
        self.events_path = None if events_path is None else str(events_path)
        options = options or FieldOptions()
        if not isinstance(surfaces, dict) and options.pointing_offset_deg is None:
            offset = read_pointing_offset(surfaces)  # from `surfaces fit --point --offset`
            if offset is not None:
                options = dataclasses.replace(options, pointing_offset_deg=offset)
        self.options = options.check()
        self.header = {"surfaces": surfaces_doc(self.surfaces)["surfaces"]}

    def wrap(self, writer, joint_set, sensor_to_world: dict | None = None, output=None):
        check_against_sensors(self.surfaces, sensor_to_world or {})
        if self.events_path is not None and output is not None and self.events_path == str(
                output) and self.events_path != "-":
            raise UsageError(f"--events {self.events_path}: the same file as the fused output")
        fields = SurfaceFields(self.surfaces, joint_set, self.options)
        events = EventsWriter(self.events_path) if self.events_path is not None else None
        return SurfacesWriter(writer, fields, events)


class SurfacesWriter:
    """A fused writer whose frames get the surfaces fields; events to their own writer."""

    def __init__(self, inner, fields: SurfaceFields, events: EventsWriter | None):
        self.inner = inner
        self.fields = fields
        self.events = events
        self.last_usec = None
        # frames are worked out BATCH at a time (array calls over all their bodies); an output
        # read as it is written (stdout, a FIFO: --follow, jq) and a live run (flush() after
        # every frame) get each frame at once
        out = getattr(inner, "out", None)
        self.batch = 1 if out is None or getattr(out, "direct", True) else BATCH
        self.pending: list = []
        self.annotated = None  # the last frame written, with its fields (live: its sink's)

    @property
    def out(self):  # the fused output (its Output: whether it is a stream)
        return self.inner.out

    @property
    def frames_written(self) -> int:
        return self.inner.frames_written

    def write(self, frame, inputs=None) -> None:
        self.pending.append((frame, inputs))
        if len(self.pending) >= self.batch:
            self._drain()

    def _drain(self) -> None:
        pending, self.pending = self.pending, []
        if not pending:
            return
        results = self.fields.steps([(f.timestamp_usec, f.ids, f.positions_mm, f.confidence)
                                     for f, _ in pending])
        for (frame, inputs), (extra, events) in zip(pending, results, strict=True):
            self.annotated = dataclasses.replace(frame, extra=extra)
            self.inner.write(self.annotated, inputs)
            if self.events is not None and events:
                self.events.write(events)
            self.last_usec = frame.timestamp_usec

    def flush(self) -> None:
        self._drain()
        self.inner.flush()
        if self.events is not None:
            self.events.flush()

    def commit(self) -> list[str]:
        """Both outputs final; returns the warnings of the run (kinfuse.surfaces.fields)."""
        self._drain()
        closing = self.fields.finish(self.last_usec)
        if self.events is not None:
            self.events.write(closing)
        self.inner.commit()
        if self.events is not None:
            self.events.commit()
        return self.fields.warnings()

    def abandon(self) -> None:
        if self.events is not None:
            self.events.abandon()
        self.inner.abandon()
