"""ROS 2 nodes of the analysis package (they import rclpy; the library modules do not)."""
