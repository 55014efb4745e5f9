description: vtfsa, end to end (a CNN trunk; no patch size, no dropout argument)
family: vtfsa
params:
  train.lr: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  train.weight_decay: {type: float, low: 0.0, high: 0.1}
  train.warmup_epochs: {type: float, low: 0.0, high: 5.0}
  train.batch_size: {type: categorical, choices: [32, 64, 128]}
  train.label_smoothing: {type: float, low: 0.0, high: 0.2}
  train.augment: {type: categorical, choices: [false, true]}
  train.augment_strength: {type: float, low: 0.05, high: 0.4, when: {train.augment: true}}
  train.epochs: {type: int, low: 20, high: 60, step: 10}
