# `make demo`: the main job on the embedded synthetic town.
synth:
  preset: demo
  seed: 0
# RANSAC trials per image pair in the matches' verification: 2000 instead of COLMAP's 10 000; of the 2016
# pairs of the 64 photographs, a third do not overlap and spend every trial (matching 49.7 -> 38.2 s, the
# same 64 registered images and control-point fit; docs/benchmarks.md)
sfm:
  verify_max_trials: 2000
# a draft fit sized for a 2-core laptop: images at 1/4, 600 iterations, at most 20 000 Gaussians per
# block, two blocks at once (one thread each). For a real fit set `quality: default` and drop the
# three budget overrides (docs/fit.md)
fit:
  quality: draft
  iterations: 600
  downscale: 4
  densify: {max_gaussians: 20000}
  workers: 2
# the depth export, two blocks at once
export:
  workers: 2
# the coarse wind case, one direction (west), background cells of 8 m x 1.3 (docs/cfd.md)
cfd:
  cell_m: 8
  iterations: 300
# the demo's quality targets (issue #23), checked and printed at the end of the run
targets:
  sfm.n_registered: ">= 64"
  fit.test_psnr_db: ">= 28"
  export.score.fscore_0.5: ">= 0.90"
  export.score.accuracy_m: "<= 0.15"
stages: [synth, check, sfm, partition, fit, export, segment, ground, buildings, uav-ground, uav-buildings, fusion, cfd,
         viewer, report]
