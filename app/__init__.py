"""VeriROS CA: a certificate authority for ROS 2 waypoint missions."""

__version__ = "0.1.0"
