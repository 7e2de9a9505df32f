"""The ROS-free core of drivirl. Nothing in this package may import rclpy."""
