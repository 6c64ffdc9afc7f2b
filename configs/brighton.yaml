# `python tools/bench_real_data.py brighton`: gsrecon run on the 18 Brighton drone photos (docs/real-data.md).
# A draft fit sized for a 2-core laptop: images at 1/8 (the undistorted 3876 x 2179 px photos at 485 x 272 px,
# about 14 cm on the ground), 800 iterations, at most 20 000 Gaussians per block.
fit:
  quality: draft
  iterations: 800
  downscale: 8
  densify: {max_gaussians: 20000}
segment_model: models/treeseg-real.onnx
