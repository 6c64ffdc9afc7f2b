# `python tools/bench_real_data.py brighton`: gsrecon run on the 18 Brighton drone photos (docs/real-data.md).
# A draft fit sized for a 2-core laptop: images at 1/8 (500 x 281 px, about 14 cm on the ground), 800
# iterations, at most 20 000 Gaussians per block. At 1/4 a block takes about 16 minutes on 2 cores.
fit:
  quality: draft
  iterations: 800
  downscale: 8
  densify: {max_gaussians: 20000}
segment_model: models/treeseg-real.onnx
