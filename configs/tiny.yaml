# A few-minutes run on the tiny town (the draft chain of docs/fit.md).
synth:
  preset: tiny
  seed: 0
fit:
  quality: draft
stages: [synth, check, sfm, partition, fit, export, segment, ground, buildings, uav-ground, uav-buildings, fusion, cfd]
