"""The estimator core: models, the filter bank, probabilities, whiteness statistics. Imports neither rclpy nor the parameter schema."""
