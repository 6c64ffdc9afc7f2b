# `make demo`: the main job on the embedded synthetic town.
synth:
  preset: demo
  seed: 0
stages: [synth, check, sfm, partition, fit, export, segment, ground, buildings, fusion, cfd]
