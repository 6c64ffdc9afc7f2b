"""gsrecon: UAV photographs (and laser scans) to dense clouds, true orthophotos and building solids.

Conventions (stated once, used everywhere; see ``docs/architecture.md``):

* World frame: projected, metric, x east, y north, z up; metres.
* Cameras: OpenCV (+x right, +y down, +z forward); ``viewmat`` is world->camera 4x4;
  pixel (u, v) has its centre at (u + 0.5, v + 0.5).
* Quaternions are (w, x, y, z).
* Rasters are north-up with a GeoTIFF-style transform, see :class:`gsrecon.core.frames.RasterGrid`.
"""

__version__ = "0.1.0"
