"""Ground / non-ground classification of airborne or UAV point clouds, and the DTM.

The cloth itself is the maintained ``cloth-simulation-filter`` package (Zhang et al. 2016). Around it,
three things of our own make it hold on real, steep terrain without per-site tuning, and two more
keep the walls, the bushes and the returns under which a pulse went on out of the ground:

1. **Low-noise removal** first: points lying below a vertical gap of ``outlier_gap_m`` at the bottom
   of their 3x3-cell neighbourhood (multipath and other below-ground returns). A single such
   cluster pins the inverted cloth far below the terrain and costs CSF a whole region.
2. **Levelling passes**: CSF is re-run on the cloud minus a smooth DTM made from the previous
   pass's ground. The cloth then only has to follow the residual relief; on steep terrain a rigid
   cloth hangs between ridges and loses 30-50 % of the ground in one pass.
3. **DTM re-test**: the ground set is grown and pruned against a DTM interpolated from it: a point is
   ground when ``-(t0 + k_below * s) <= z - DTM <= t0 + k_above * s``, with ``s`` the DTM slope there.
   The DTM used for this test fills gaps with the higher of a membrane interpolation and the nearest
   ground value, so both concave (valley bottoms) and convex (ridges, terrace edges) gaps end up
   *above* their missing ground points and are accepted from below, where objects never are.
4. **Wall feet** taken back out: a ground point with points in most 0.2 m height bands up to 2.5 m over
   its 3x3 cells (a wall standing on it) is not ground (:mod:`~gsrecon.geom.ground.walls`).
5. **Last returns**: a lidar return its pulse went on below (return number < number of returns) is not
   ground.
6. **Low vegetation** taken out where the cloud has colours: a green ground point standing above the
   bare ground (the opening of the lowest ground points with a 3 m window) by more than the noise allows
   is class 3 (:mod:`~gsrecon.geom.ground.lowveg`).

The data-driven parameter rule (:func:`~gsrecon.geom.ground.rule.choose_parameters`) sets the cloth resolution from the
point spacing, the rigidness from the terrain slope and the tolerances from the vertical noise;
it is one rule for every cloud, recorded in the result.

``method="hisa"`` is the alternative of gaussian-splatting-buildings-cfd §2.3.1 (:func:`hisa_ground`): the
lowest dense 2 m height interval is the ground — fast and exact on flat sites, wrong wherever the terrain
spans more than one interval (then per tile, ``hisa_tile_m``).

Modules: ``config`` (config, parameters, result), ``lownoise``, ``csf`` (the package on one cloud),
``cloth_pool`` (tiles in worker processes), ``rule`` (the parameter rule), ``retest`` (DTM and re-test),
``walls`` (wall feet), ``lowveg`` (low vegetation), ``hisa``, ``filter`` (:func:`ground_filter`; :func:`ground_from_classes` for a cloud whose provider
classified its ground), ``io`` (:func:`write_ground`, :func:`read_ground`).
"""

from gsrecon.geom.ground.config import (GROUND, LOW_NOISE, LOW_VEGETATION, OTHER, GroundConfig, GroundParameters,
                                        GroundResult)
from gsrecon.geom.ground.csf import csf_ground
from gsrecon.geom.ground.filter import ground_filter, ground_from_classes
from gsrecon.geom.ground.hisa import hisa_ground
from gsrecon.geom.ground.io import read_ground, write_ground

__all__ = ["GROUND", "LOW_NOISE", "LOW_VEGETATION", "OTHER", "GroundConfig", "GroundParameters", "GroundResult", "csf_ground",
           "ground_filter", "ground_from_classes", "hisa_ground", "read_ground", "write_ground"]
