"""Bags (rosbag2 MCAP) and numpy <-> message conversions. No rclpy at import time."""
