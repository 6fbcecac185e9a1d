"""One sensor on the network: its header (put once, and answered as a query for late joiners),
its frames, and a liveliness token that goes when the process does."""

from __future__ import annotations

import socket
import time
from datetime import datetime, timezone

from kinfuse.skeleton import BodyFrame
from kinfuse.transport import keys, wire


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


class SensorPublisher:
    """Publishes one sensor's body frames under kinfuse/<rig>/<sensor>/...; a context manager.
    `header` is the body-stream header record (kinfuse.io.bodies_jsonl.header_record)."""

    def __init__(self, session, rig: str, header: dict):
        import zenoh

        self.rig = keys.check_name(rig, "rig")
        self.sensor = keys.check_name(str(header["sensor"]), "sensor")
        self.session = session
        self.publisher_id = str(session.zid())
        self.header_bytes = wire.header_payload(header, socket.gethostname(), self.publisher_id,
                                                utc_now())
        self._header_key = keys.header_key(self.rig, self.sensor)
        self.frames_published = 0
        self.frames_heard = 0  # of them, put while a subscriber of the frames was known
        self._entities = []
        self._listened = False
        try:
            self._queryable = session.declare_queryable(self._header_key, self._answer)
            self._entities.append(self._queryable)
            # express: each frame leaves at once instead of waiting for a batch to fill; block:
            # a frame is never dropped when the link's queue is full (Zenoh's default for puts
            # drops them), it goes late, and the fuser counts it late: measured on a loaded
            # 2-core machine, a fuser starved for 0.6 s otherwise lost frames of every sensor
            self._bodies = session.declare_publisher(
                keys.bodies_key(self.rig, self.sensor), encoding=zenoh.Encoding.APPLICATION_JSON,
                express=True, congestion_control=zenoh.CongestionControl.BLOCK)
            self._entities.append(self._bodies)
            self._token = session.liveliness().declare_token(
                keys.token_key(self.rig, self.sensor, self.publisher_id))
            self._entities.append(self._token)
            session.put(self._header_key, self.header_bytes,
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except BaseException:
            self.close()
            raise

    def _answer(self, query) -> None:
        query.reply(self._header_key, self.header_bytes)

    def heard(self) -> bool:
        """Whether a subscriber of this sensor's frames is known (Zenoh's matching status):
        frames put before are not sent anywhere."""
        return bool(self._bodies.matching_status.matching)

    def announce(self) -> None:
        """Put the header again (a subscriber that came after the first put gets it before
        the frames that follow)."""
        import zenoh

        self.session.put(self._header_key, self.header_bytes,
                         encoding=zenoh.Encoding.APPLICATION_JSON)

    def publish(self, frame: BodyFrame) -> None:
        self.publish_line(wire.frame_payload(frame))

    def publish_line(self, line: bytes) -> None:
        """One frame line as it is (a recorded line needs no re-encoding)."""
        self._bodies.put(line, attachment=wire.attachment(self.publisher_id,
                                                          time.time_ns() // 1000))
        self.frames_published += 1
        # asked of Zenoh until the first subscriber shows (then every 30th frame): whether the
        # frames reach anyone, for the summary's "nobody subscribed" warning
        if not self.frames_heard or self.frames_published % 30 == 0:
            self._listened = self.heard()
        self.frames_heard += self._listened

    def close(self) -> None:
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception:  # the session may already be closed; nothing left to undo
                pass
        self._entities = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
