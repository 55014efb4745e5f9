description: The demo on the synthetic world (v3), sized for a 2-core CPU (about five minutes).
data:
  dataset: synthetic
  image_size: 64
  vision_frames: 3
  touch_frames: 3
  test_fraction: 0.2  # objects: 60% train, 20% val (selects best.ckpt), 20% test
  val_fraction: 0.2
synthetic:
  num_samples: 3000
  num_objects: 400  # world v3: at least 10 objects per material in val and in test
model:
  name: convitac_micro
  # the cheap CEC: E^c on the last frame at half size, decided on val over 5 seeds of world v3
  # (val, cheap - full: +0.000; docs/reports/cec-default.md), on a world whose Stage 1 aligned
  # little; at 32 px an E^c aligned at 64 px loses its alignment (same report)
  cec_frames: 1
  cec_image_size: 32
contrastive:
  encoder: vit_micro
  epochs: 15
  batch_size: 128
  lr: 0.001
  temperature: 0.2
  augment: false  # the cross-modal pair is the view; SimCLR's augmentations stalled Stage 1 here
train:
  epochs: 20  # the whole schedule runs (cosine to 0); best.ckpt is the best val epoch
  batch_size: 64
  lr: 0.001
run:
  out_dir: runs
  precision: 32-true  # at width 64-96 bf16 autocast costs more than it saves on CPU (benchmarks/)
