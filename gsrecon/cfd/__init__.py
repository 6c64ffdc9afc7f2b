"""Urban wind from our buildings: OpenFOAM cases (called as programs), mesh convergence (GCI),
pedestrian comfort and wind-field rasters (the splatting paper's section 4)."""
