"""The parameter schema and the ROS 2 parameters-file reader and writer."""
