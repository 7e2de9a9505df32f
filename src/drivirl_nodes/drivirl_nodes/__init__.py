"""drivirl: personalized driving-behaviour modelling with max-ent IRL, as ROS 2 nodes.

``drivirl_nodes.core`` is the ROS-free method (NumPy/SciPy/pandas); ``drivirl_nodes.nodes``
and the conversion / bag modules are the thin rclpy shell around it.
"""
