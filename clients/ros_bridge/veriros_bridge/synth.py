"""Write rosbag2 recordings without ROS 2 (rosbags), for tests, benchmarks and trying the bridge out.

    with BagWriter("mission_bag", storage="mcap") as bag:
        bag.write("/veriros/mission_start", "std_msgs/msg/Empty", 0)
        bag.write("/odom", "nav_msgs/msg/Odometry", 50_000_000, {"twist.twist.linear.x": 0.4})
        bag.write("/veriros/leg_done", "std_msgs/msg/String", 3_500_000_000, {"data": "leg-1"})

Messages are built with every field at its default (zero, empty string, empty sequence) and the given
`field.path: value` overrides. Extra message definitions (e.g. Nav2's action goals) can be registered as
`.msg` text with `register_msg`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

_NUMPY = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
          "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
          "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def typestore_humble() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def register_msg(typestore: Any, typename: str, text: str) -> None:
    """Register a message definition given as `.msg` text (`geometry_msgs/PoseStamped[] poses`)."""
    from rosbags.typesys import get_types_from_msg

    typestore.register(get_types_from_msg(text, typename))


def _base_default(kind: str) -> Any:
    if kind == "string" or kind == "wstring":
        return ""
    if kind == "bool":
        return False
    if kind.startswith("float"):
        return 0.0
    return 0


def _default(typestore: Any, node: Any) -> Any:
    from rosbags.interfaces import Nodetype

    kind, detail = node
    if kind == Nodetype.BASE:
        return _base_default(detail[0])
    if kind == Nodetype.NAME:
        return default_message(typestore, detail)
    sub, length = detail
    if sub[0] == Nodetype.BASE and sub[1][0] in _NUMPY:
        return np.zeros(length if kind == Nodetype.ARRAY else 0, dtype=_NUMPY[sub[1][0]])
    if kind == Nodetype.ARRAY:
        return [_default(typestore, sub) for _ in range(length)]
    return []


def default_message(typestore: Any, typename: str, fields: Mapping[str, Any] | None = None) -> Any:
    """A `typename` message with defaults everywhere and `fields` ({"a.b.c": value}) set."""
    _, defs = typestore.fielddefs[typename]
    cls = typestore.types[typename]
    msg = cls(**{name: _default(typestore, node) for name, node in defs})
    for path, value in (fields or {}).items():
        *head, last = path.split(".")
        target = msg
        for part in head:
            target = getattr(target, part)
        setattr(target, last, value)
    return msg


class BagWriter:
    """A rosbag2 recording being written: `.db3` (storage "sqlite3") or `.mcap` (storage "mcap")."""

    def __init__(self, path: Path | str, *, storage: str = "sqlite3", typestore: Any = None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
        self.typestore = typestore or typestore_humble()
        self._writer = Writer(Path(path), version=9, storage_plugin=plugin)
        self._conns: dict[str, Any] = {}
        self.count = 0

    def __enter__(self) -> "BagWriter":
        self._writer.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self._writer.close()

    def write(self, topic: str, typename: str, ts_ns: int, fields: Mapping[str, Any] | Any = None) -> None:
        """Append one message at `ts_ns` (a message object, or field overrides for a default message)."""
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, typename, typestore=self.typestore)
            self._conns[topic] = conn
        msg = fields if hasattr(fields, "__msgtype__") else default_message(self.typestore, typename, fields)
        self._writer.write(conn, ts_ns, self.typestore.serialize_cdr(msg, typename))
        self.count += 1
