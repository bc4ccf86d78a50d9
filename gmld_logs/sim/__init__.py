"""Simulator: ray-cast LiDAR in procedural worlds along real and procedural trajectories."""
