"""The simulated PR2 as a ROS 2 robot in its own process (``crowdgrasp sim --ros2``).

Imports rclpy; only the ROS 2 code paths import this package.
"""
