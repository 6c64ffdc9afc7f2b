"""The web viewer of a run (``gsrecon viewer``): a static CesiumJS site of the buildings (3D Tiles 1.1), the
dense cloud, the orthophoto and the wind rasters, that works offline; :mod:`gsrecon.viewer.serve` serves it.

The names below are imported when first used (:func:`gsrecon.core.lazy.package_face`)."""

from gsrecon.core.lazy import package_face

__all__ = ["SiteResult", "ViewerConfig", "write_site"]
__getattr__, __dir__ = package_face(__name__, {"SiteResult": "site", "ViewerConfig": "config",
                                               "write_site": "site"})
