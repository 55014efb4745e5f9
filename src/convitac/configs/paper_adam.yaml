description: The paper's optimisation as stated (Adam, lr 0.1, batch 16, 30 epochs), for comparison; not the default.
train:
  optimizer: adam
  lr: 0.1
  weight_decay: 0.0
  batch_size: 16
  epochs: 30
  warmup_epochs: 0
  schedule: constant
