"""Geometric back end: ground, vegetation, buildings, roofs and solids from point clouds."""
