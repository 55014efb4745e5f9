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
  num_objects: 160  # 20 objects per material: 12 / 4 / 4 for train / val / test
  workers: 2
model:
  name: convitac_micro
contrastive:
  encoder: vit_micro
  epochs: 30
  batch_size: 128
  lr: 0.001
  temperature: 0.2
  augment: false
train:
  epochs: 60
  patience: 10
  batch_size: 64
  lr: 0.001
run:
  out_dir: runs
  precision: 32-true
