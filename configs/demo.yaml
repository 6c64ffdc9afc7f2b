# `make demo`: the main job on the embedded synthetic town.
synth:
  preset: demo
  seed: 0
# a draft fit sized for a 2-core laptop (about 2 minutes per block): images at 1/4, 800
# iterations, at most 20 000 Gaussians per block. For a real fit set `quality: default` and drop
# the three overrides (docs/fit.md)
fit:
  quality: draft
  iterations: 800
  downscale: 4
  densify: {max_gaussians: 20000}
# the coarse wind case, one direction (west), background cells of 8 m x 1.3 (docs/cfd.md)
cfd:
  cell_m: 8
  iterations: 300
stages: [synth, check, sfm, partition, fit, export, segment, ground, buildings, uav-ground, uav-buildings, fusion, cfd,
         viewer, report]
