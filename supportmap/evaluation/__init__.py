"""Evaluation metrics and batch evaluation (floor 5)."""
