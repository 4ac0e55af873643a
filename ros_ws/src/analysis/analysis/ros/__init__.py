"""The ROS side of the analysis package: launcher (``mgncs run``), domain-id allocation, graph
inspection and fault injection, and run-directory results. Imports rclpy lazily."""
