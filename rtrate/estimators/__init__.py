"""Estimators: pure objects turning paired measurements into rate estimates."""
