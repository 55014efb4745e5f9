description: ObjectFolder Real material classification (7 classes), the paper's 70/30 split by object.
data:
  dataset: objectfolder_real
  task: material
  protocol: default  # or benchmark (split.json)
  test_fraction: 0.3
  image_size: 224
  vision_frames: 1
  touch_frames: 1
model:
  name: convitac_small
  fusion: concat
  conditioning: both
contrastive:
  encoder: dino_vit_s16
  epochs: 30
train:
  epochs: 30
  batch_size: 16
  lr: 0.0001
