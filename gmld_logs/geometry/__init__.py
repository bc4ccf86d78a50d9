"""Geometry: SE(3) transforms, quaternions and pose interpolation (numpy, vectorised)."""
