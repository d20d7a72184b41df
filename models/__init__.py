"""Placeholder: filled by the stage issues (see ../shared/DESIGN.md)."""
