"""The thin ROS 2 shell: nodes, QoS, parameters, markers, process supervision.

Only this layer imports rclpy (checked by tests/test_layers.py).
"""
