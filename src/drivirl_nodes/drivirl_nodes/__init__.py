"""drivirl: personalized driving-behaviour modelling with max-ent IRL, as ROS 2 nodes.

Three layers, imports pointing down only (checked by ``tests/test_layers.py``):

* ``core``     -- the method: data readers, road, scenes, sampler, environment model, features,
  reward, IRL, metrics, baselines, forecasting. NumPy/SciPy only; no rclpy, no orchestration.
* ``pipeline`` -- ROS-free orchestration: sources, protocol, training, report, online scheduling.
  ``io`` (bags, message conversions) sits beside it and imports no rclpy at import time.
* ``ros``      -- the thin rclpy shell: nodes, QoS, process supervision.
"""
__version__ = "0.3.0"
