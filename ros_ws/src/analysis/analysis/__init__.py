"""mgncs analysis library (no rclpy imports here; ROS nodes live in the .nodes subpackage)."""
