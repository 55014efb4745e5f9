# convitac tune: the best of 16 finished trials of search space 'convitac' (trial 11, val accuracy 0.6844).
# Its tuned keys: {"model.drop_rate": 0.03484078649989482, "model.kwargs.drop_path_rate": 0.0047245148018025245, "model.kwargs.patch_size": 8, "train.augment": false, "train.batch_size": 64, "train.epochs": 40, "train.label_smoothing": 0.0017736062068485709, "train.lr": 0.00034421794129925904, "train.warmup_epochs": 1.3850608913657103, "train.weight_decay": 0.02589450556863028}
# Seed 0's configuration; `convitac train --config THIS` reproduces its val.
description: tuned convitac (convitac tune, trial 11)
data:
  dataset: synthetic
  root: null
  cache: null
  protocol: default
  task: material
  image_size: 64
  vision_frames: 3
  touch_frames: 3
  frame_stride: 1
  window_stride: 1
  vision_key: null
  touch_key: null
  labels: task
  label_map: null
  background: none
  normalize: imagenet
  test_fraction: 0.2
  val_fraction: 0.2
  split_seed: 0
  split_file: null
  properties_csv: null
  skip_missing: false
  allow_duplicates: false
  allow_outside_root: false
  num_workers: 0
synthetic:
  world: sim
  version: 3
  num_samples: 1600
  num_objects: 320
  num_materials: 8
  distractors: 2
  confuser_prob: 0.9
  probes: 2
  single_probe_prob: 0.7
  jitter: 0.25
  nuisance: 1.0
  urdf_share: 0.25
  cache: null
  workers: 2
  noise: 0.03
  label_noise: 0.1
  seed: 0
model:
  name: convitac_micro
  fusion: concat
  conditioning: both
  conditioning_source: stage1
  cec_tokens: patch
  cec_residual: false
  cec_shared_proj: true
  cec_frames: 1
  cec_image_size: 32
  cec_pool_residual: false
  cec_attend: joint
  token_grid: null
  embed_dim: null
  depth: null
  drop_rate: 0.03484078649989482
  vision_weights: null
  touch_weights: null
  touch_format: auto
  freeze_touch: false
  touch_offset: 5
  kwargs:
    patch_size: 8
    drop_path_rate: 0.0047245148018025245
contrastive:
  encoder: dino_vit_micro
  weights: null
  temperature: 0.2
  intra_modal: false
  augment: false
  epochs: 15
  batch_size: 128
  lr: 0.001
  weight_decay: 0.05
  warmup_epochs: 1.0
  dino_epochs: 3
  dino_out_dim: 256
  dino_momentum: 0.996
train:
  optimizer: adamw
  lr: 0.00034421794129925904
  weight_decay: 0.02589450556863028
  momentum: 0.9
  epochs: 40
  patience: null
  min_epochs: 0
  label_fraction: 1.0
  batch_size: 64
  warmup_epochs: 1.3850608913657103
  schedule: cosine
  grad_clip: 1.0
  label_smoothing: 0.0017736062068485709
  augment: false
  augment_strength: 0.15
  cache_contrastive: true
  modality_dropout: 0.0
  aux_heads: 0.0
  ogm_alpha: 0.0
  ogm_noise: true
probe:
  preset: mvitac
  features: null
  epochs: null
  lr: null
  batch_size: 256
  trunk: pretrained
run:
  seed: 0
  accelerator: auto
  devices: '1'
  num_nodes: 1
  strategy: auto
  sync_batchnorm: false
  precision: 32-true
  attention: auto
  compile: false
  threads: null
  log_every: 20
  ckpt_every: 0
