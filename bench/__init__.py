"""Benchmarks of the performance budget (../shared/DESIGN.md). Run: python -m bench [--quick]."""
