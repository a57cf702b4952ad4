"""Live ROS 2 through rclpy: subscribe to the certificate's topics as they appear, and publish its status.

rclpy is imported only here, so the bridge installs and replays without ROS 2.

* **No queue that drops.** The executor is spun by the bridge's own producer thread (`spin_once` between
  messages): a subscription callback only appends the message to a list that the producer empties right
  after, into the evidence engine and the spool. When the bridge is slower than the publishers, messages
  wait in DDS (reliable, keep-all subscriptions), not in a bounded queue of ours.
* **QoS.** Each topic is subscribed once it is on the graph, with a profile its publishers can all match:
  reliable if every publisher is reliable (else best effort), transient-local if every publisher offers it
  (else volatile), keep-all history. So a latched `mission_start` published before the bridge started is
  delivered, and a best-effort sensor topic is still received. A publisher that appears later with a
  profile the subscription cannot match is logged.
* **Message types** are resolved by importing the message module (`std_msgs/msg/String` ->
  `std_msgs.msg.String`), never through `rosidl_runtime_py` (not shipped as a wheel).
* **Signals.** rclpy is initialised with its signal handlers off: the bridge's own SIGINT/SIGTERM handler
  sets a stop event, so rclpy's context is never shut down under a running executor.
"""

from __future__ import annotations

import importlib
import logging
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from veriros_bridge.errors import BridgeError

log = logging.getLogger("veriros.bridge")
Message = tuple[str, int, Any]
STATUS_TOPIC = "/veriros/status"


def import_message_type(type_name: str, where: str) -> Any:
    """The rclpy message class for `pkg/msg/Name` (also `pkg/Name`), by importing `pkg.msg`."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or parts[1] != "msg" or not all(p.isidentifier() for p in parts):
        raise BridgeError(f"{where}: {type_name!r} is not a ROS 2 message type name (package/msg/Name)")
    pkg, _, name = parts
    try:
        module = importlib.import_module(f"{pkg}.msg")
    except ImportError as exc:
        raise BridgeError(f"{where}: cannot import message type {type_name!r}: no Python module {pkg}.msg "
                          f"({exc}); install the package that defines it (e.g. ros-<distro>-{pkg.replace('_', '-')})"
                          ) from None
    cls = getattr(module, name, None)
    if cls is None or not hasattr(cls, "_TYPE_SUPPORT"):
        known = sorted(n for n in dir(module) if not n.startswith("_") and n[:1].isupper())
        raise BridgeError(f"{where}: message type {type_name!r} does not exist: {pkg}.msg has no {name} "
                          f"(it has {', '.join(known[:20])})")
    return cls


def require_rclpy() -> None:
    """Fail early (before fetching anything) when live mode cannot work here."""
    try:
        import rclpy  # noqa: F401
    except ImportError:
        raise BridgeError("live mode needs ROS 2 (rclpy): source your ROS 2 setup, or install the bridge with "
                          "the [ros] extra; or replay a recording") from None


class LiveSource:
    """Messages from live ROS 2 topics (see the module docstring). Use as a context manager."""

    def __init__(self, node_name: str = "veriros_bridge", *, discovery_s: float = 0.5,
                 message_types: Mapping[str, str] | None = None, settle_s: float = 2.0) -> None:
        require_rclpy()
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self._rclpy = rclpy
        self._context = rclpy.context.Context()
        rclpy.init(context=self._context, signal_handler_options=SignalHandlerOptions.NO)
        self._node: Any = rclpy.create_node(node_name, context=self._context)
        self._executor = SingleThreadedExecutor(context=self._context)
        self._executor.add_node(self._node)
        self._inbox: list[Message] = []
        self._subscribed: dict[str, Any] = {}
        self._subscribed_at: dict[str, float] = {}
        self._start_seen = False
        self.settle_s = settle_s
        self._qos_of: dict[str, tuple[Any, Any]] = {}
        self._warned_unmatched: set[str] = set()
        self._types = dict(message_types or {})
        self._discovery_s = discovery_s
        self._closed = False
        self.identity = f"live:{uuid.uuid4()}"
        self.description = f"live ROS 2 node {node_name}"
        self.received = 0

    @property
    def node(self) -> Any:
        return self._node

    def close(self) -> None:
        """Destroy the node and shut this bridge's own rclpy context down (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._executor.shutdown(timeout_sec=1.0)
            self._node.destroy_node()
        finally:
            self._rclpy.try_shutdown(context=self._context)

    def __enter__(self) -> LiveSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _profile_for(self, topic: str) -> tuple[Any, Any] | None:
        """(reliability, durability) every publisher of `topic` can match, or None when it has none yet."""
        from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

        infos = self._node.get_publishers_info_by_topic(topic)
        if not infos:
            return None
        reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
        latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
        return (ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)

    def _subscribe_new(self, topics: set[str], first: set[str]) -> None:
        """Subscribe what appeared; `first` (the mission start) before everything else (see `messages`)."""
        from rclpy.qos import HistoryPolicy, QoSProfile

        graph = dict(self._node.get_topic_names_and_types())
        wanted_now = set(topics)
        if first and not self._start_settled(first):
            wanted_now = first & set(topics)
        for name in sorted(wanted_now):
            if name in self._subscribed:
                self._check_late_publishers(name)
                continue
            types = graph.get(name)
            if not types:
                continue
            wanted = self._types.get(name)
            if wanted is not None and wanted not in types:
                raise BridgeError(f"{name} carries {', '.join(types)}, not the {wanted} given for it")
            if len(types) > 1 and wanted is None:
                raise BridgeError(f"{name} carries several message types ({', '.join(types)}); name one with "
                                  f"--message-type {name}=TYPE")
            type_name = wanted or types[0]
            msg_type = import_message_type(type_name, f"topic {name}")
            profile = self._profile_for(name)
            if profile is None:
                continue
            reliability, durability = profile
            qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=reliability, durability=durability)
            self._subscribed[name] = self._node.create_subscription(msg_type, name, self._callback(name), qos)
            self._subscribed_at[name] = time.monotonic()
            self._qos_of[name] = profile
            log.info("subscribed to %s (%s, %s, %s)", name, type_name, reliability.name.lower(),
                     durability.name.lower())

    def _start_settled(self, first: set[str]) -> bool:
        """True once the mission start can no longer arrive after messages of other topics.

        A latched (transient-local) mission start is delivered a moment after its subscription matches; a
        message on another topic taken before it would count as "before the mission start" and be no
        evidence (a bridge restarted mid-mission would lose samples that way). So the other topics wait
        until a mission start arrived, or for `settle_s` after the mission start topics were subscribed.
        """
        if self._start_seen:
            return True
        subscribed = [self._subscribed_at.get(t) for t in first]
        if any(t is None for t in subscribed):
            return False
        return time.monotonic() - max(t for t in subscribed if t is not None) >= self.settle_s

    def _check_late_publishers(self, name: str) -> None:
        """A publisher that appeared after we subscribed and cannot match our profile is worth a warning."""
        if name in self._warned_unmatched:
            return
        now = self._profile_for(name)
        if now is None:
            return
        reliability, durability = self._qos_of[name]
        if (now[0] != reliability and reliability.name == "RELIABLE") or \
                (now[1] != durability and durability.name == "TRANSIENT_LOCAL"):
            self._warned_unmatched.add(name)
            log.warning("a publisher of %s appeared whose QoS does not match the bridge's %s/%s subscription; "
                        "restart the bridge to receive it", name, reliability.name.lower(), durability.name.lower())

    def _callback(self, topic: str) -> Callable[[Any], None]:
        inbox = self._inbox
        clock = self._node.get_clock()

        def callback(msg: Any) -> None:
            inbox.append((topic, int(clock.now().nanoseconds), msg))

        return callback

    def messages(self, topics: set[str], *, rate: float = 0.0, should_stop: Callable[[], bool] | None = None,
                 first: set[str] | None = None, on_tick: Callable[[], None] | None = None
                 ) -> Iterator[Message | None]:
        """Yield messages on `topics` as they arrive until `should_stop()`; None when a spin brought nothing.

        `first` are the mission start topics: subscribed before the others (see `_start_settled`).
        """
        first = set(first or ())
        del rate  # live messages come at the publishers' pace
        inbox = self._inbox
        spin_once = self._executor.spin_once
        next_discovery = 0.0
        waiting_for_start = bool(first)
        while not (should_stop is not None and should_stop()):
            now = time.monotonic()
            if waiting_for_start and self._start_settled(first):
                waiting_for_start = False
                next_discovery = 0.0  # the mission start is in (or cannot be): subscribe the rest now
            if now >= next_discovery:
                self._subscribe_new(topics, first)
                next_discovery = now + self._discovery_s
            if on_tick is not None:
                on_tick()  # e.g. publish the status: rclpy is only ever used from this thread
            spin_once(timeout_sec=0.05)
            if inbox:
                batch = inbox[:]
                inbox.clear()
                if waiting_for_start and any(t in first for t, _, _ in batch):
                    self._start_seen = True
                self.received += len(batch)
                yield from batch
            else:
                yield None
