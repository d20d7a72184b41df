"""Geometry helpers shared by several packages (numpy/scipy only)."""
