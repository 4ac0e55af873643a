"""mgncs sim_plant library (no rclpy imports here; ROS nodes live in the .nodes subpackage)."""
