"""Geometry: SE(3) and axis-angle, point clouds, planes, SDF queries, tet-mesh surfaces, metrics."""
