"""Measurement scripts: accuracy and speed of the package's estimators against simulator ground truth."""
