"""Correspondence evaluation: geodesic errors, the FAUST protocol, reports."""
