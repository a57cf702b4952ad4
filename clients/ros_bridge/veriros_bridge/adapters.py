"""Where messages come from: a rosbag2 recording (`rosbags`, no ROS 2 needed) or live ROS 2 (`live`).

Both yield `(topic, time stamp in ns, message)` in time order, messages being objects whose fields are read
by attribute (`msg.twist.twist.linear.x`), as rosbags and rclpy both give them. Replay uses the recording's
time stamps (receive time), live uses the node's clock at reception. rclpy is imported only by `LiveSource`,
so the bridge installs and replays without ROS 2.

Topic names are read as ROS 2 resolves them: a recording whose topics have no leading `/` (`chatter`) is
replayed as `/chatter`, the name an event map binds. A replay that reads fewer messages on a topic the
certificate needs than the recording's own index holds (e.g. a bag directory whose `metadata.yaml`
disagrees with its storage file) fails with `IncompleteReplay` instead of reporting success.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from veriros_bridge.errors import BridgeError, IncompleteReplay

log = logging.getLogger("veriros.bridge")
Message = tuple[str, int, Any]


class BagSource:
    """A rosbag2 recording: a bag directory (metadata.yaml + .db3/.mcap) or a single .db3 / .mcap file."""

    def __init__(self, path: Path | str) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if not self.path.exists():
            raise BridgeError(f"recording {self.path} does not exist")
        try:
            self._reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        except Exception as exc:  # noqa: BLE001 - rosbags raises several unrelated error types
            raise BridgeError(f"cannot read recording {self.path}: {exc}") from None
        r = self._reader
        counts: dict[str, int] = {}
        types: dict[str, str] = {}
        for c in r.connections:
            name = ros_topic(c.topic)
            counts[name] = counts.get(name, 0) + c.msgcount
            types[name] = c.msgtype
        self.topic_counts = counts
        self.topic_types = types
        self.start_time = int(r.start_time) if counts else 0
        self.end_time = int(r.end_time) if counts else 0
        self.message_count = int(r.message_count)
        ident = {"kind": "rosbag2", "path": str(self.path.resolve()), "messages": self.message_count,
                 "start": self.start_time, "end": self.end_time,
                 "topics": sorted([t, types[t], counts[t]] for t in counts)}
        self.identity = json.dumps(ident, sort_keys=True)
        self.description = f"rosbag2 {self.path.name}: {self.message_count} messages, {len(counts)} topics"

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> "BagSource":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def has_messages(self, topics: set[str]) -> bool:
        return any(self.topic_counts.get(t, 0) for t in topics)

    def messages(self, topics: set[str], *, rate: float = 0.0,
                 should_stop: Callable[[], bool] | None = None) -> Iterator[Message]:
        """Messages on `topics` in time order (others are not even deserialized); `rate` > 0 paces them."""
        conns = [c for c in self._reader.connections if ros_topic(c.topic) in topics]
        if not conns:
            return
        names = {c.id: ros_topic(c.topic) for c in conns}
        read: dict[str, int] = {}
        deserialize = self._reader.deserialize
        wall0 = time.monotonic()
        first: int | None = None
        for conn, ts, raw in self._reader.messages(connections=conns):
            if should_stop is not None and should_stop():
                return
            if rate > 0:
                if first is None:
                    first = ts
                wait = wall0 + (ts - first) / 1e9 / rate - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            topic = names.get(conn.id, ros_topic(conn.topic))
            try:
                msg = deserialize(raw, conn.msgtype)
            except Exception as exc:  # noqa: BLE001
                raise BridgeError(f"cannot decode a {conn.msgtype} message on {topic} at {ts} ns: {exc}") from None
            read[topic] = read.get(topic, 0) + 1
            yield topic, int(ts), msg
        short = sorted((t, read.get(t, 0), self.topic_counts[t]) for t in topics
                       if read.get(t, 0) < self.topic_counts.get(t, 0))
        if short:
            detail = ", ".join(f"{t}: {got} of {want}" for t, got, want in short)
            hint = ""
            if self.path.is_dir():
                files = sorted(str(f) for f in self.path.iterdir() if f.suffix in (".db3", ".mcap"))
                hint = (f"; its metadata.yaml may not match its storage file (e.g. a different QoS profile): "
                        f"try the storage file itself ({', '.join(files)})" if files else "")
            raise IncompleteReplay(f"recording {self.path} holds more messages than could be read on topics "
                                   f"the certificate needs ({detail}){hint}")


def ros_topic(name: str) -> str:
    """A recorded topic name as ROS 2 resolves it: with its leading `/`."""
    return name if name.startswith("/") else "/" + name


def source_id(identity: str, settings: dict[str, Any]) -> str:
    """A stable id for (recording, bridge settings that change the tuples): same id, same tuples."""
    doc = json.dumps({"source": identity, "settings": settings}, sort_keys=True, default=str)
    return "replay:" + hashlib.sha256(doc.encode()).hexdigest()[:32]
