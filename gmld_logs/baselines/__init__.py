"""Baseline methods run on the same data and protocol as GMLD."""
