"""Offline commands on recorded bags: replay, validate, report, fit, simulate."""
