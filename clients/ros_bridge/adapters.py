"""Where messages come from: a rosbag2 recording (`rosbags`, no ROS 2 needed) or live ROS 2 (`rclpy`).

Both yield `(topic, time stamp in ns, message)` in time order, messages being objects whose fields are read
by attribute (`msg.twist.twist.linear.x`), as rosbags and rclpy both give them. Replay uses the recording's
time stamps (receive time), live uses the node's clock at reception. rclpy is imported only by `LiveSource`,
so the bridge installs and replays without ROS 2.
"""

from __future__ import annotations

import hashlib
import json
import logging
import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Self

from clients.ros_bridge.errors import BridgeError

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
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
            types[c.topic] = c.msgtype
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

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def has_messages(self, topics: set[str]) -> bool:
        return any(self.topic_counts.get(t, 0) for t in topics)

    def messages(self, topics: set[str], *, rate: float = 0.0,
                 should_stop: Callable[[], bool] | None = None) -> Iterator[Message]:
        """Messages on `topics` in time order (others are not even deserialized); `rate` > 0 paces them."""
        conns = [c for c in self._reader.connections if c.topic in topics]
        if not conns:
            return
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
            try:
                msg = deserialize(raw, conn.msgtype)
            except Exception as exc:  # noqa: BLE001
                raise BridgeError(f"cannot decode a {conn.msgtype} message on {conn.topic} at {ts} ns: {exc}") from None
            yield conn.topic, int(ts), msg


def source_id(identity: str, settings: dict[str, Any]) -> str:
    """A stable id for (recording, bridge settings that change the tuples): same id, same tuples."""
    doc = json.dumps({"source": identity, "settings": settings}, sort_keys=True, default=str)
    return "replay:" + hashlib.sha256(doc.encode()).hexdigest()[:32]


def require_rclpy() -> None:
    """Fail early (before fetching anything) when live mode cannot work here."""
    try:
        import rclpy  # type: ignore[import-not-found,unused-ignore]  # noqa: F401
    except ImportError:
        raise BridgeError("live mode needs ROS 2 (rclpy); source your ROS 2 setup, or replay a recording") \
            from None


class LiveSource:
    """Live ROS 2 through rclpy: subscribes to the topics the certificate needs, as they appear."""

    def __init__(self, node_name: str = "veriros_bridge", discovery_s: float = 1.0) -> None:
        try:
            import rclpy  # type: ignore[import-not-found,unused-ignore]
            from rclpy.node import Node  # type: ignore[import-not-found,unused-ignore]
        except ImportError:
            raise BridgeError("live mode needs ROS 2 (rclpy); source your ROS 2 setup, or replay a recording") \
                from None
        self._rclpy = rclpy
        rclpy.init()
        self._node: Any = Node(node_name)
        self._queue: queue.Queue[Message] = queue.Queue(maxsize=100_000)
        self._subscribed: set[str] = set()
        self._discovery_s = discovery_s
        self.identity = f"live:{uuid.uuid4()}"
        self.description = f"live ROS 2 node {node_name}"

    def _subscribe_new(self, topics: set[str]) -> None:
        from rosidl_runtime_py.utilities import get_message  # type: ignore[import-not-found,unused-ignore]

        for name, types in self._node.get_topic_names_and_types():
            if name in topics and name not in self._subscribed and types:
                msg_type = get_message(types[0])

                def callback(msg: Any, topic: str = name) -> None:
                    stamp = self._node.get_clock().now().nanoseconds
                    try:
                        self._queue.put_nowait((topic, int(stamp), msg))
                    except queue.Full:
                        log.error("live queue full: dropping a message on %s (the bridge cannot keep up)", topic)

                self._node.create_subscription(msg_type, name, callback, 100)
                self._subscribed.add(name)
                log.info("subscribed to %s (%s)", name, types[0])

    def messages(self, topics: set[str], *, rate: float = 0.0,
                 should_stop: Callable[[], bool] | None = None) -> Iterator[Message]:
        from rclpy.executors import SingleThreadedExecutor  # type: ignore[import-not-found,unused-ignore]

        executor = SingleThreadedExecutor()
        executor.add_node(self._node)
        spinner = threading.Thread(target=executor.spin, name="rclpy-spin", daemon=True)
        spinner.start()
        next_discovery = 0.0
        try:
            while not (should_stop is not None and should_stop()):
                if time.monotonic() >= next_discovery and self._subscribed != topics:
                    self._subscribe_new(topics)
                    next_discovery = time.monotonic() + self._discovery_s
                try:
                    yield self._queue.get(timeout=0.1)
                except queue.Empty:
                    continue
        finally:
            executor.shutdown()
            self._node.destroy_node()
            self._rclpy.shutdown()
