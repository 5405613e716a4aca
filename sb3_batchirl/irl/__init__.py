"""Inverse reinforcement learning steps (max-margin, projection) for batch apprenticeship learning."""
