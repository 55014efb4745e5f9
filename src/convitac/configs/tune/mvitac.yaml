description: mvitac's linear probe on its frozen pretrained trunk (the pretraining itself is not searched)
family: mvitac
params:
  probe.lr: {type: float, low: 1.0e-4, high: 1.0e-1, log: true}
  probe.batch_size: {type: categorical, choices: [64, 256]}
  probe.epochs: {type: categorical, choices: [50, 100, 200]}
