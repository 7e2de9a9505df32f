"""The ROS-free pipeline: sources, protocol, training, report, online scheduling, CLIs.

It imports ``drivirl_nodes.core`` (the method) and ``drivirl_nodes.io`` (bags, conversions);
never rclpy, never ``drivirl_nodes.ros``.
"""
