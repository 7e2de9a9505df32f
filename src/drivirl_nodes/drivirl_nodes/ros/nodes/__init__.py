"""The rclpy shell: one small module per node. Nodes convert messages and call the core."""
