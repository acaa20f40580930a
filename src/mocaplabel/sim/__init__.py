"""Synthetic subjects and multi-person scene composition with ground truth."""
