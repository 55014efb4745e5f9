description: The Feeling of Success grasp-outcome prediction, during stage, object-wise split. Needs data.cache (data prepare).
data:
  dataset: feeling_of_success
  task: grasp
  protocol: default  # or mvitac (MViTac 32/8 objects), objects (data.split_file)
  test_fraction: 0.2
  image_size: 224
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
