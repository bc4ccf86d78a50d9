"""Ingest: logs -> keyframes, pose graphs and tf as Arrow tables in a work directory."""
