"""The stages' run functions, one module per group of stages that share their libraries: ``town`` (synth,
check), ``sfm`` (sfm, partition), ``splat`` (fit, export: torch, Lightning), ``segment`` (ONNX Runtime),
``clouds`` (canopy, ground, buildings), ``fusion``, ``cfd`` and ``seeing`` (viewer, report: matplotlib). The
stage table (:mod:`gsrecon.pipeline.stages`) names each run as ``"module:function"``; a module is imported
when one of its stages runs."""
