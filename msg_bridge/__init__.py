"""ROS 2 message <-> numpy bridge: pure functions on rclpy and rosbags messages alike (duck typing)."""
