title: "Sim world, grasp: the fusion network without conditioning (Table V's Concat row)"
reference: Concat
chance: true
columns:
  synthetic:
    - {task: grasp, paper: FoS}
rows:
  - {name: Concat, model: convitac, overrides: {model.fusion: concat, model.conditioning: none}}
pairs: []
paper: {}
