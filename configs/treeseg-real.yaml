# Tree segmentation for real orthophotos at 0.5 m: fine-tuned from the synthetic model on a real
# orthophoto labelled from classified lidar (SWISSIMAGE + swissSURFACE3D, ../shared/data/detectree_swiss/lidar)
# mixed with synthetic towns resampled to 0.5 m. `make treeseg-real-model` runs it.
# Data: python tools/make_treeseg_data.py --seeds 100-115 --out data/treeseg
seed_everything: 0
trainer:
  max_epochs: 30
  accelerator: cpu
  log_every_n_steps: 10
  default_root_dir: runs/treeseg-real
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs/treeseg-real, name: tb}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitor: val/dice, mode: max, save_last: true, filename: "best-{epoch}"}
model:
  base_channels: 16
  depth: 4
  separable: true
  layer_norm: true
  reduce_1x1: true
  lr: 0.002
  dice_weight: 1.0
  bce_weight: 0.5
  gsd_m: 0.5
  init_from: models/treeseg-synth.pt
  image_every_n_epochs: 5
data:
  pairs:
    - {image: ../shared/data/detectree_swiss/lidar/ref-img.tif, label: ../shared/data/detectree_swiss/lidar/lidar.laz}
  roots: [data/treeseg/seed_100, data/treeseg/seed_101, data/treeseg/seed_102, data/treeseg/seed_103,
         data/treeseg/seed_104, data/treeseg/seed_105, data/treeseg/seed_106, data/treeseg/seed_107,
         data/treeseg/seed_108, data/treeseg/seed_109, data/treeseg/seed_110, data/treeseg/seed_111,
         data/treeseg/seed_112, data/treeseg/seed_113, data/treeseg/seed_114, data/treeseg/seed_115]
  gsd_m: 0.5
  tile_px: 96
  stride_px: 32
  split: blocks
  block_px: 192
  val_fraction: 0.25
  real_fraction: 0.5
  epoch_tiles: 256
  batch_size: 16
  photometric: real
  scale_range: [0.7, 1.4]
