"""Evaluation with the paper protocols: place recognition, registration, trajectory error."""
