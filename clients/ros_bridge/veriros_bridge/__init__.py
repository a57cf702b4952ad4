"""The robot side of VeriROS CA (SPEC §9): ROS 2 messages in, evidence tuples out, nothing lost on the way.

`veriros-bridge` fetches a certificate and checks its signature, maps ROS 2 messages to events through the
certificate's `event_map` (`events`), computes robustness online for its timing properties (`monitor`, with
RTAMT as the reference semantics) and counters for its probabilistic ones (`engine`), spools every tuple to
SQLite before it is sent (`spool`) and posts them in batches with retries (`client`, `runner`). Messages come
from a rosbag2 recording (`.db3` or `.mcap`, read with `rosbags`) or from live ROS 2 through `rclpy`
(`adapters`, imported only when used).
"""

from veriros_bridge.errors import BridgeError

__all__ = ["BridgeError"]
