"""Figures and the report, from run directories and study outputs."""
