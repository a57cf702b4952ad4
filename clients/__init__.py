"""Clients of the VeriROS CA that ship with the service (the robot side lives in `clients.ros_bridge`)."""
