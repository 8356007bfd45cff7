"""Offline analysis: the design check, accuracy against truth, plots."""
