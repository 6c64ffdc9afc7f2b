"""Multi-source fusion: register terrestrial scans with UAV clouds, fuse, mesh, report precision."""

from gsrecon.core.similarity import Similarity, angles_to_rotation, solve_similarity
from gsrecon.fusion.fuse import FuseConfig, FuseResult, fuse
from gsrecon.fusion.mesh import MeshConfig, MeshResult, mesh_cloud
from gsrecon.fusion.pairs import PointPairs, read_pairs
from gsrecon.fusion.precision import precision_table
from gsrecon.fusion.register import RegisterConfig, Registration, RegistrationError, register

__all__ = ["FuseConfig", "FuseResult", "MeshConfig", "MeshResult", "PointPairs", "RegisterConfig", "Registration",
           "RegistrationError", "Similarity", "angles_to_rotation", "fuse", "mesh_cloud", "precision_table",
           "read_pairs", "register", "solve_similarity"]
