"""ROS 2 nodes of sim_plant (import rclpy; the library modules of the package do not)."""
