# A seconds-long run on the tiny town (what the tests use).
synth:
  preset: tiny
  seed: 0
stages: [synth, check, sfm, partition, fit, export, segment, ground, buildings, fusion, cfd]
