"""Evaluation protocols and metrics of the repair stages."""
