"""The web viewer of a run (``gsrecon viewer``): a static CesiumJS site of the buildings (3D Tiles 1.1), the
dense cloud, the orthophoto and the wind rasters, that works offline; :mod:`gsrecon.viewer.serve` serves it."""

from gsrecon.viewer.site import ViewerConfig, SiteResult, write_site  # noqa: F401
