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
  epochs: 60  # a ceiling: early stopping on val ends every run (README: how it was set)
  patience: 10  # val plateaus for several epochs before the camera side is learned (seen on val)
  batch_size: 64
  lr: 0.001
run:
  out_dir: runs
  precision: 32-true
