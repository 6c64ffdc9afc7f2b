"""The tolerances of the tests that compare a fast path with its reference (or a round trip with its input),
each with why it is not zero and the worst difference measured, so a tolerance is never loosened without
evidence. Measured 2026-12-18 over the whole suite (CPU, 2 threads) by recording the largest |a - b| at
every comparison; a new comparison records its own.

Each entry: ``name: (tolerance, why, measured worst)``.
"""

TOLERANCES = {
    # splatting
    "raster_image": (2e-5, "float32 sums in another order (per-item partial sums vs one matmul), products of "
                           "transmittance; depth ~5 m", 2.9e-6),
    "raster_grad_rel": (1e-4, "the same, relative to max |grad| (the second moments of the backward in float64)", 3.5e-6),
    "resume": (1e-6, "a resumed fit takes exactly the steps of an uninterrupted one", 0.0),
    "gaussian_ply": (1e-5, "3DGS PLY stores float32; positions shifted by a float64 origin", 0.0),
    "ray_vs_local": (1e-4, "the same fit_block in a Ray worker (1 thread) and in-process (2 threads)", 0.0),
    "workers_vs_local": (1e-4, "the same fit_block in a worker process (1 thread) and in-process (2 threads)", 0.0),
    "propagation_ncc": (2e-4, "vectorised NCC against the per-patch-point reference: float32 sums", 2.2e-5),
    # tree segmentation
    "onnx_vs_torch": (1e-4, "ONNX Runtime's float32 kernels on the exported (centring-folded) model against "
                             "PyTorch in float64 (the export check) or eager float32 (the predictions)", 3.6e-6),
    "onnx_fixed_shapes": (1e-5, "ONNX Runtime's session with the input shape fixed against its session with free "
                                 "dimensions: other kernels' float32 sums (probabilities; both shipped models at "
                                 "2 x 448²: 1.6e-6)", 2.4e-7),
    "unet_merge": (1e-5, "the 1x1 reduction ahead of the bilinear upsampling against after it: float32 sums in "
                         "another order", 2.0e-6),
    "centring_fold": (1e-5, "the LayerNorm centring folded into the convolution weights against subtracting the "
                            "channel mean: float32 sums in another order", 2.4e-6),
    "scale_fold": (1e-5, "the LayerNorm scales folded into the convolutions downstream against applied after the "
                         "normalisation: float32 sums in another order", 2.4e-6),
    "fold_float64": (1e-10, "both folds computed in float64 against the original model in float64: an identity "
                            "up to float64 rounding", 5.6e-15),
    "tiled_vs_whole": (1e-5, "tile blending away from tile borders against one whole-image pass", 1.8e-7),
    "streamed_vs_memory": (1e-6, "the GeoTIFF streamed strip by strip against the image in memory", 0.0),
    # files
    "las_mm": (6e-4, "LAS coordinates on a 1 mm grid: at most half a millimetre off", 5.0e-4),
    "las_input_order": (1e-3, "the same 1 mm grid, read back through laspy", 5.0e-4),
}


def tol(name: str) -> float:
    return TOLERANCES[name][0]
