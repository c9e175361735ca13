"""Demonstrations (make demo, make demo-replay); not part of the estimator."""
