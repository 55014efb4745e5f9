# Budgets of `convitac tables`: which registered sizes the rows use and the schedule.
# `models` maps a row's model (or `convitac`) to a name suffix/prefix; `encoders` maps a row's
# contrastive encoder (dino | vit | cnn) to a registered encoder; `overrides` are dotted config
# keys applied on top of the dataset's preset (synthetic: `demo`, or the one `--config` names);
# `synthetic` (the world's size) only on the demo preset's world, as a named preset brings its own.
smoke:
  description: proves the pipeline (tiny models, one epoch); about a minute per seed on 2 CPU cores
  size: test
  convitac: test_convitac
  encoders: {dino: test_dino_vit, vit: test_vit, cnn: test_resnet}
  dino_epochs: 1
  overrides:
    data.image_size: 32
    data.vision_frames: 2
    data.touch_frames: 2
    train.epochs: 1
    train.batch_size: 32
    contrastive.epochs: 1
    contrastive.batch_size: 32
    contrastive.dino_out_dim: 64
    probe.epochs: 10
    run.precision: 32-true
  synthetic:
    synthetic.num_samples: 240
    synthetic.num_objects: 40
demo:
  description: numbers worth reading on the synthetic world (world v3, every cell the whole 40-epoch schedule, best epoch on val); hours of cell time per seed on 2 CPU cores
  size: micro
  convitac: convitac_micro
  encoders: {dino: dino_vit_micro, vit: vit_micro, cnn: resnet_micro}
  dino_epochs: 3
  overrides:
    data.image_size: 64
    data.vision_frames: 3
    data.touch_frames: 3
    train.epochs: 40  # every cell runs all 40 (no early stopping); best_epoch is recorded
    train.batch_size: 64
    contrastive.epochs: 15
    contrastive.batch_size: 128
    contrastive.dino_out_dim: 256
    run.precision: 32-true
  synthetic:  # the demo preset's world v3: at least 10 objects per material in val and test
    synthetic.num_samples: 3000
    synthetic.num_objects: 400
paper:
  description: the paper's settings (224 px, ViT-S/16 encoders, ResNet-18/50 baselines, 30 epochs, batch 16); for a GPU
  size: ""
  convitac: convitac_small
  encoders: {dino: dino_vit_s16, vit: vit_small, cnn: resnet18}
  dino_epochs: 20
  overrides:
    data.image_size: 224
    train.epochs: 30
    train.batch_size: 16
    contrastive.epochs: 100
    contrastive.batch_size: 128
    contrastive.dino_out_dim: 4096
    probe.epochs: null
    run.precision: auto
  synthetic:
    synthetic.num_samples: 3000
