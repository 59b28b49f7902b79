"""Evaluation: per-frame depth metrics, scoring of recordings and models, the corruption benchmark and
the pictures."""
