description: Touch and Go material classification (20 classes) with the published lists; set data.root or data.cache.
data:
  dataset: touch_and_go
  task: material  # or roughness (train_rough.txt lists), hardness (derived from material)
  protocol: default
  image_size: 224
  vision_frames: 3
  touch_frames: 3
  num_workers: 2
model:
  name: convitac_small
  fusion: concat
  conditioning: both
contrastive:
  encoder: dino_vit_s16
  epochs: 30
  batch_size: 64
train:
  epochs: 30
  batch_size: 16
  lr: 0.0001
