"""mm_estimator: a ROS 2 multi-model estimator (bank of Kalman filters, model probabilities, validation)."""

__version__ = '0.1.0'
