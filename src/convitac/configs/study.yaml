description: "The evidence setting (world v3, demo models), every cell trained to convergence on val."
data:
  dataset: synthetic
  image_size: 64
  vision_frames: 3
  touch_frames: 3
  test_fraction: 0.2
  val_fraction: 0.2
synthetic:
  num_samples: 3000
  num_objects: 400
model:
  name: convitac_micro
contrastive:
  encoder: vit_micro
  epochs: 30  # Stage 1 longer than the demo's: its loss still fell at 15 epochs
  batch_size: 128
  lr: 0.001
  temperature: 0.2
  augment: false
train:
  epochs: 60  # every cell runs the whole schedule, cosine to 0, and keeps its best val epoch
  batch_size: 64
  lr: 0.001
run:
  out_dir: runs
  precision: 32-true
