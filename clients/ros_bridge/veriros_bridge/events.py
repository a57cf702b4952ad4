"""From ROS 2 messages to bridge events: the event map, and `topic:field.path` signal references (SPEC §9).

An event map sends a ROS topic (optionally `topic:field.path`, the field holding the value) to a label:

| label | message | meaning |
| --- | --- | --- |
| `mission_start` | any (std_msgs/msg/Empty) | mission time 0 |
| `leg_done` | a string field, default `data` (std_msgs/msg/String) | the leg with that job id is complete |
| `trial` | a bool field, default `data` (std_msgs/msg/Bool) | one trial of every probabilistic property; false = failure |
| `trial:<property id>` | as `trial` | one trial of that property only |
| `ignore` | - | drop a topic the default map would use |

The default map is `{"/veriros/mission_start": "mission_start", "/veriros/leg_done": "leg_done",
"/perception/ok": "trial"}`. A certificate's `bindings.event_map` is merged over it: its entries win, and a
label it binds to any topic no longer comes from the default topic (so `{"/nav/leg_complete": "leg_done"}`
moves leg completion to that topic rather than adding a second one, and binding any `trial:<id>` retires
the default `/perception/ok` trial topic; bind it again explicitly to keep it).
"""

from __future__ import annotations

import operator
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from veriros_bridge.errors import BridgeError

MISSION_START = "mission_start"
LEG_DONE = "leg_done"
TRIAL = "trial"
IGNORE = "ignore"

DEFAULT_EVENT_MAP: dict[str, str] = {
    "/veriros/mission_start": MISSION_START,
    "/veriros/leg_done": LEG_DONE,
    "/perception/ok": TRIAL,
}

_TOPIC = re.compile(r"^/?[A-Za-z_~{][A-Za-z0-9_/{}~]*$")
_STEP = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


@dataclass(frozen=True)
class FieldRef:
    """`topic:field.path`: where a value lives in a message (`twist.twist.linear.x`, `poses[0].pose.position.x`)."""

    topic: str
    path: str
    getter: Callable[[Any], Any]

    def get(self, msg: Any) -> Any:
        """The value at `path` in `msg`; BridgeError naming the path when the message has no such field."""
        try:
            return self.getter(msg)
        except (AttributeError, IndexError, TypeError):
            raise BridgeError(f"a message on {self.topic} has no field {self.path!r}") from None


def compile_path(path: str) -> Callable[[Any], Any]:
    """A fast getter for a dotted field path with optional list indexes (`a.b[2].c`)."""
    if not path:
        raise BridgeError("empty field path")
    steps: list[tuple[str, list[int]]] = []
    for part in path.split("."):
        m = _STEP.match(part)
        if not m:
            raise BridgeError(f"field path {path!r}: {part!r} is not a field name (letters, digits, _, [index])")
        steps.append((m.group(1), [int(i) for i in re.findall(r"\d+", m.group(2))]))
    if all(not idx for _, idx in steps):
        return operator.attrgetter(path)  # the common case, done in C

    def get(msg: Any) -> Any:
        v = msg
        for name, idx in steps:
            v = getattr(v, name)
            for i in idx:
                v = v[i]
        return v

    return get


def check_topic(topic: str, where: str) -> str:
    if not _TOPIC.match(topic):
        raise BridgeError(f"{where}: {topic!r} is not a ROS topic name")
    return topic if topic.startswith("/") else "/" + topic


def parse_ref(text: str, where: str, default_field: str | None = None) -> FieldRef:
    """Parse `topic:field.path` (or a bare topic when `default_field` is given)."""
    if not isinstance(text, str):
        raise BridgeError(f"{where} must be a string 'topic:field.path'")
    topic, sep, path = text.partition(":")
    if not sep:
        if default_field is None:
            raise BridgeError(f"{where}: {text!r} must be 'topic:field.path', e.g. '/odom:twist.twist.linear.x'")
        path = default_field
    topic = check_topic(topic, where)
    return FieldRef(topic, path, compile_path(path))


@dataclass(frozen=True)
class Binding:
    """One topic's role: its label (with the target property for `trial:<id>`) and where its value is."""

    label: str
    ref: FieldRef
    property_id: str | None = None


def resolve_event_map(certificate_map: Mapping[str, str] | None, probabilistic_ids: tuple[str, ...]) -> list[Binding]:
    """Merge a certificate's event map over the default one and check it (labels, topics, property ids)."""
    cert = dict(certificate_map or {})
    bound = {v.partition(":")[0] for v in cert.values() if isinstance(v, str)}
    merged: dict[str, str] = {k: v for k, v in DEFAULT_EVENT_MAP.items() if v not in bound}
    merged.update(cert)
    out: list[Binding] = []
    for key, label in merged.items():
        where = f"event_map[{key!r}]"
        if not isinstance(label, str):
            raise BridgeError(f"{where} must be a label string")
        if label == IGNORE:
            continue
        prop: str | None = None
        if label.startswith(TRIAL + ":"):
            prop = label[len(TRIAL) + 1:]
            if prop not in probabilistic_ids:
                raise BridgeError(f"{where}: {label!r} names no probabilistic property of the certificate")
            base = TRIAL
        else:
            base = label
        if base not in (MISSION_START, LEG_DONE, TRIAL):
            raise BridgeError(f"{where}: unknown label {label!r} (use mission_start, leg_done, trial, "
                              "trial:<property id> or ignore)")
        ref = parse_ref(key, where, default_field="data")
        out.append(Binding(base, ref, prop))
    return out
