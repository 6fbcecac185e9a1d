"""A sink for fused frames beside the fused writers: what a fuse run hands every written frame.

A sink has `send(FusedFrame)` and `close()` (the live fuser's Foxglove server is one; the bridges
of kinfuse.bridges are others). `SinkTee` puts one after a fused writer (JSONL, MCAP, or one
writing behind in another process): every frame the writer takes goes to the sink too, in the
fusing process, after the writer; the sink is made at the first frame (after the pipeline's
child processes were forked: a sink's sockets and threads stay in this process), and closed when
the writer commits or abandons. A sink's own trouble (a network gone) is its business: it must
never raise from send() for it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from kinfuse.io.fused import FusedFrame


class FusedSink(Protocol):
    def send(self, frame: FusedFrame) -> None: ...

    def close(self) -> None: ...


class SinkTee:
    """writer.write(frame, inputs), then sink.send(frame); commit/abandon close the sink."""

    def __init__(self, writer, make_sink: Callable[[], FusedSink]):
        self.writer = writer
        self.make_sink = make_sink
        self.sink: FusedSink | None = None

    def write(self, frame: FusedFrame, inputs=None) -> None:
        self.writer.write(frame, inputs)
        if self.sink is None:
            self.sink = self.make_sink()
        self.sink.send(frame)

    def _close_sink(self) -> None:
        if self.sink is not None:
            sink, self.sink = self.sink, None
            sink.close()

    def commit(self):
        """The writer's commit (its warnings, for an annotating writer: kinfuse.surfaces)."""
        try:
            return self.writer.commit()
        finally:
            self._close_sink()

    def abandon(self) -> None:
        try:
            self.writer.abandon()
        finally:
            self._close_sink()


class FanOut:
    """Several sinks as one: each frame to each, in order; close() closes every one."""

    def __init__(self, sinks: list[FusedSink]):
        self.sinks = list(sinks)

    def send(self, frame: FusedFrame) -> None:
        for s in self.sinks:
            s.send(frame)

    def close(self) -> None:
        for s in self.sinks:
            s.close()
