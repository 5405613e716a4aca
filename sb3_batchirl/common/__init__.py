"""Shared utilities used across sb3_batchirl."""
