"""mgncs controllers library (no rclpy imports here; ROS nodes live in the .nodes subpackage)."""
