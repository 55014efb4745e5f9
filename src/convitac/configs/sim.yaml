description: The sim world (pybullet camera, Taxim GelSight), sized to generate in a few minutes on 2 CPU cores.
data:
  dataset: synthetic
  image_size: 64
  vision_frames: 3
  touch_frames: 3
  test_fraction: 0.2
  val_fraction: 0.2
synthetic:
  world: sim
  num_samples: 1600
  num_objects: 320  # 40 objects per material: 24 / 8 / 8 for train / val / test (160 gave val 0.44)
  workers: 2
model:
  name: convitac_micro
  cec_frames: 1  # the cheap CEC, decided on val over the sim study's 5 seeds, on a world whose Stage 1 aligns nothing; at 32 px an aligned E^c loses its alignment (docs/reports/cec-default.md)
  cec_image_size: 32
  kwargs:
    patch_size: 8  # 8x8 tokens per 64 px frame; patch 16 (4x4) reached val 0.44 (docs/reports/sim.md)
contrastive:
  encoder: vit_micro
  epochs: 30
  batch_size: 128
  lr: 0.001
  temperature: 0.2
  augment: false
train:
  epochs: 60  # the whole schedule runs (no early stopping: it ended ViT runs at epoch 0-2)
  batch_size: 64
  lr: 0.001
run:
  out_dir: runs
  precision: 32-true
