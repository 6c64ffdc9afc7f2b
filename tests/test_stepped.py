"""Stepped LoD1.3 block models (geom.stepped): roof model A (orthophoto lines) and roof model B (plane
outlines) on exact synthetic stepped buildings, their parts, and bad input."""

import math

import numpy as np
import pytest
import shapely

from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.cityjson import check_solid, solid_to_trimesh
from gsrecon.geom import rooflines as L, stepped as S
from helpers import scan

THETA = math.radians(20.0)


def _rot(xy, theta=THETA):
    c, s = math.cos(theta), math.sin(theta)
    return np.asarray(xy, dtype=float) @ np.array([[c, s], [-s, c]])


def _building(rng, density=10.0, noise=0.03):
    """A 16 x 10 m building turned by 20 degrees: a 6 m block (x < 7 in its own frame) and a 9 m one,
    and its points."""
    fp = shapely.Polygon(_rot([(0, 0), (16, 0), (16, 10), (0, 10)]))
    local = scan((0, 0, 16, 10), int(density * 160), lambda xy: np.where(xy[:, 0] > 7.0, 9.0, 6.0), rng, noise)
    return fp, np.column_stack([_rot(local[:, :2]), local[:, 2]])


def _true_height(xy):
    local = _rot(xy, -THETA)
    return np.where(local[:, 0] > 7.0, 9.0, 6.0)


def _ortho(fp, gsd=0.1):
    """A true orthophoto of the building: grey ground, a darker lower block, a brighter upper one."""
    xmin, ymin, xmax, ymax = fp.buffer(4).bounds
    grid = RasterGrid.covering(xmin, ymin, xmax, ymax, gsd)
    cx, cy = grid.centres()
    xy = np.column_stack([cx.ravel(), cy.ravel()])
    inside = shapely.contains_xy(fp, xy[:, 0], xy[:, 1])
    img = np.full(len(xy), 90.0)
    img[inside] = np.where(_true_height(xy[inside]) > 7.5, 210.0, 150.0)
    img = img.reshape(grid.height, grid.width)
    return np.repeat(img[..., None], 3, axis=2).astype(np.uint8), grid


def _check_model(m, fp):
    assert m.solid is not None, m.note
    assert m.solid.lod == "1.3" and check_solid(m.solid) == []
    assert m.solid.semantics.count("RoofSurface") == 2               # two flat roofs ...
    roofs = sorted(-d for _, d in m.planes)
    assert roofs == pytest.approx([6.0, 9.0], abs=0.05)              # ... at their heights
    # the step in the right place: the volume within 0.2 m of the step's position (10 m long, 3 m high)
    vol = solid_to_trimesh(m.solid).volume
    assert vol == pytest.approx(7 * 10 * 6 + 9 * 10 * 9, abs=0.2 * 10 * 3)
    # the roof over the footprint is the true one nearly everywhere
    rng = np.random.default_rng(9)
    xy = _rot(rng.uniform((0.2, 0.2), (15.8, 9.8), (2000, 2)))
    k = m.partition.plane_of(xy)
    assert (k >= 0).all()
    z = -np.array([m.planes[i][1] for i in k])
    assert (np.abs(z - _true_height(xy)) > 0.5).mean() < 0.03


def test_planes_model_steps_two_blocks():
    rng = np.random.default_rng(1)
    fp, pts = _building(rng)
    m = S.planes_model("b", fp, 0.0, pts, S.StepConfig())
    _check_model(m, fp)
    assert "planes" in m.note and m.rmse_m < 0.2


def test_lines_model_reads_the_step_from_the_orthophoto():
    rng = np.random.default_rng(2)
    fp, pts = _building(rng)
    img, grid = _ortho(fp)
    m = L.lines_model("b", fp, 0.0, pts, img, grid, S.StepConfig())
    _check_model(m, fp)
    assert "lines" in m.note


def test_lines_model_without_lines_is_one_block():
    rng = np.random.default_rng(3)
    fp, pts = _building(rng)
    blank = np.full((50, 50, 3), 128, np.uint8)                      # the orthophoto shows nothing
    grid = RasterGrid(x0=fp.bounds[0] - 1, y0=fp.bounds[3] + 1, gsd_m=0.5, width=50, height=50)
    m = L.lines_model("b", fp, 0.0, pts, blank, grid, S.StepConfig())
    assert m.solid is not None and check_solid(m.solid) == [] and len(m.planes) == 1


def test_refine_lines_merges_bridges_and_drops():
    fp = shapely.box(0, 0, 20, 10)
    segs = np.array([
        [1.0, 5.00, 6.0, 5.05],       # two collinear pieces with a 1 m gap: one line from x=1 to 13
        [7.0, 5.10, 13.0, 5.02],
        [2.0, 5.30, 5.0, 5.32],       # a close parallel one (0.3 m off): merged into it
        [15.0, 2.0, 15.02, 8.0],      # a perpendicular line
        [16.0, 1.0, 16.5, 1.5],       # short and diagonal: dropped
        [0.5, 0.2, 19.5, 0.2],        # the outline: dropped
        [25.0, 5.0, 30.0, 5.0],       # off the building: dropped
    ])
    lines = L.refine_lines(segs, fp, 0.0, S.StepConfig())
    assert len(lines) == 2
    horiz = [ln for ln in lines if abs(ln.direction[1]) < 1e-9]
    vert = [ln for ln in lines if abs(ln.direction[0]) < 1e-9]
    assert len(horiz) == 1 and len(vert) == 1                        # snapped to the building's axes
    assert horiz[0].length == pytest.approx(12.0, abs=0.1) and abs(horiz[0].point[1] - 5.1) < 0.1
    assert abs(vert[0].point[0] - 15.0) < 0.05
    cells = L.cells_from_lines(fp, lines)
    assert len(cells) == 4 and sum(c.area for c in cells) == pytest.approx(200.0)


def test_dominant_directions_snap_to_the_footprint_axes():
    ang = np.array([0.02, -0.03, 0.01, math.pi / 2 + 0.02, math.pi / 2 - 0.01, 0.8])
    w = np.array([5.0, 4.0, 3.0, 4.0, 3.0, 0.5])
    dirs = L.dominant_directions(ang % math.pi, w, math.radians(8), theta=0.0)
    assert dirs == pytest.approx([0.0, math.pi / 2])                 # 0.8 rad: under 10 % of the length


def test_heights_mode_and_grid_max():
    assert S.mode_height(np.array([5.0, 5.05, 5.1, 5.12, 7.0, 9.0]), 0.25) == pytest.approx(5.075)
    xyz = np.array([[0.1, 0.1, 3.0], [0.2, 0.3, 4.0], [0.7, 0.1, 2.0]])
    assert sorted(S.grid_max(xyz, 0.5)) == [2.0, 4.0]
    k = S.roof_intervals(np.r_[np.full(50, 3.0), np.full(3, 6.0), np.full(40, 9.0)], 1.5, 10)
    assert k.sum() == 90


def test_merge_blocks_keeps_a_receivers_height():
    cells = [shapely.box(0, 0, 5, 5), shapely.box(5, 0, 10, 5), shapely.box(10, 0, 15, 5),
             shapely.box(0, 5, 15, 5.1)]                              # a 1.5 m2 sliver along all three
    samples = [np.full(30, 5.0), np.full(30, 5.3), np.full(30, 8.0), np.full(30, 12.0)]
    source = np.array([0, 1, 2, 3])                                   # the sliver: another plane's samples
    labels, heights = S.merge_blocks(cells, source, samples, np.median, S.StepConfig())
    assert labels[0] == labels[1] == labels[3] != labels[2]           # 5.0 and 5.3 merged, the sliver joined
    assert sorted(heights) == pytest.approx([5.15, 8.0])              # ... without plane 3's samples


def test_plane_outline_is_the_rotated_rectangle():
    rng = np.random.default_rng(4)
    local = rng.uniform((0, 0), (12, 6), (800, 2))
    pts = np.column_stack([_rot(local), 5.0 + rng.normal(0, 0.02, len(local))])
    truth = shapely.Polygon(_rot([(0, 0), (12, 0), (12, 6), (0, 6)]))
    from gsrecon.geom.raster import point_spacing

    (poly, idx), = S.plane_outlines(pts, truth.buffer(2.0), THETA, point_spacing(pts), S.StepConfig())
    assert len(idx) == len(pts)
    assert poly.intersection(truth).area / poly.union(truth).area > 0.95
    # regularised: nearly all of the outline runs along the building's axes (a gap in the points may
    # leave a small notch)
    ring = np.asarray(poly.exterior.coords)
    d = np.diff(ring, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    off_axis = L._angle_diff(2 * (np.arctan2(d[:, 1], d[:, 0]) - THETA), 0) / 2
    assert length[off_axis < math.radians(1)].sum() > 0.9 * length.sum()


def test_bad_input():
    with pytest.raises(ConfigError, match="cell_height"):
        S.StepConfig(cell_height="max")
    with pytest.raises(ConfigError, match="direction_deg"):
        S.StepConfig(direction_deg=60)
    fp = shapely.box(0, 0, 10, 10)
    flat = np.column_stack([np.random.default_rng(0).uniform(0, 10, (30, 2)), np.zeros(30)])
    m = S.planes_model("b", fp, 0.0, flat[:5], S.StepConfig())      # too few points for a plane
    assert m.solid is None and "LoD1.2" in m.note
    with pytest.raises(InputDataError, match="enough points"):
        S.merge_blocks([fp], np.array([-1]), [], np.median, S.StepConfig())
