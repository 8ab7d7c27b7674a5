"""The bridge as a ROS 2 participant: one rclpy node on the robot's graph (``crowdgrasp bridge --ros2``).

Nothing here imports rclpy at import time: ``runtime.require_rclpy()`` checks for it, and every module
that needs it imports it inside its functions, so the web process and the worker never load it.
"""
