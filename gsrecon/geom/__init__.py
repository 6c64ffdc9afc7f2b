"""Geometric back end: ground, vegetation, buildings, roofs and solids from point clouds."""

from gsrecon.geom.ground import GroundConfig, GroundResult, filter_errors, ground_filter

__all__ = ["GroundConfig", "GroundResult", "filter_errors", "ground_filter"]
