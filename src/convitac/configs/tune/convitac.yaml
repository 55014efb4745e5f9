description: ConViTac with CEC (Table I's row, DINO + SimCLR Stage 1); its controls take the same recipe
family: convitac
encoder: dino
overrides: {model.conditioning: both}
params:
  train.lr: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  train.weight_decay: {type: float, low: 0.0, high: 0.1}
  train.warmup_epochs: {type: float, low: 0.0, high: 5.0}
  train.batch_size: {type: categorical, choices: [32, 64, 128]}
  model.drop_rate: {type: float, low: 0.0, high: 0.3}
  model.kwargs.drop_path_rate: {type: float, low: 0.0, high: 0.2}
  train.label_smoothing: {type: float, low: 0.0, high: 0.2}
  train.augment: {type: categorical, choices: [false, true]}
  train.augment_strength: {type: float, low: 0.05, high: 0.4, when: {train.augment: true}}
  model.kwargs.patch_size: {type: categorical, choices: [8, 16]}
  train.epochs: {type: int, low: 20, high: 60, step: 10}
