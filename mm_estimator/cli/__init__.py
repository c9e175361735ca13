"""The ``mm-estimator`` command line: one module per command."""
