description: The demo on the synthetic world, sized for a 2-core CPU (about five minutes).
data:
  dataset: synthetic
  image_size: 64
  vision_frames: 3
  touch_frames: 3
  test_fraction: 0.3
synthetic:
  num_samples: 3000
  num_objects: 64
model:
  name: convitac_micro
contrastive:
  encoder: vit_micro
  epochs: 8
  batch_size: 128
  lr: 0.002
train:
  epochs: 12
  batch_size: 64
  lr: 0.001
run:
  out_dir: runs
