"""The ROS 2 layer: the node, its diagnostics, rclpy message helpers, the player and echo."""
