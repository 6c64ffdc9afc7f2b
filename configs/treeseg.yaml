# Tree segmentation on synthetic orthophotos. Data: python tools/make_treeseg_data.py --seeds 100-115 --out data/treeseg
seed_everything: 0
trainer:
  max_epochs: 10
  accelerator: cpu
  log_every_n_steps: 10
  default_root_dir: runs/treeseg
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args: {save_dir: runs/treeseg, name: tb}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {monitor: val/dice, mode: max, save_last: true, filename: "best-{epoch}"}
model:
  base_channels: 16
  depth: 4
  separable: true
  layer_norm: true
  reduce_1x1: true
  lr: 0.003
  dice_weight: 1.0
  bce_weight: 0.5
  gsd_m: 0.1
data:
  roots: [data/treeseg/seed_100, data/treeseg/seed_101, data/treeseg/seed_102, data/treeseg/seed_103,
         data/treeseg/seed_104, data/treeseg/seed_105, data/treeseg/seed_106, data/treeseg/seed_107,
         data/treeseg/seed_108, data/treeseg/seed_109, data/treeseg/seed_110, data/treeseg/seed_111,
         data/treeseg/seed_112, data/treeseg/seed_113, data/treeseg/seed_114, data/treeseg/seed_115]
  tile_px: 256
  stride_px: 192
  val_fraction: 0.3
  batch_size: 8
