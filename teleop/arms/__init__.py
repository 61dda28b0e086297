"""Arm backends (drivers) and the per-arm writer that streams set-points to them."""
