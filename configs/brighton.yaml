# `python tools/bench_real_data.py brighton`: gsrecon run on the 18 Brighton drone photos (docs/real-data.md).
# A draft fit sized for a 2-core laptop, as in configs/demo.yaml: images at 1/4 (1000 x 562 px), 800
# iterations, at most 20 000 Gaussians per block.
fit:
  quality: draft
  iterations: 800
  downscale: 4
  densify: {max_gaussians: 20000}
segment_model: models/treeseg-synth.onnx
