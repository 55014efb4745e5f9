title: "Table III: the contrastive encoder's architecture"
reference: Baseline
columns:
  synthetic:
    - {task: material, paper: TaG}
    - {task: grasp, paper: FoS}
  touch_and_go:
    - {task: material, paper: TaG}
  feeling_of_success:
    - {task: grasp, paper: FoS}
  objectfolder_real:
    - {task: material, paper: OFR}
rows:
  - {name: Baseline, model: convitac, overrides: {model.conditioning: none}}
  - {name: CNN, model: convitac, encoder: cnn}
  - {name: ViT, model: convitac, encoder: vit}
  - {name: DINO, model: convitac, encoder: dino}
  - {name: "learned queries, no encoder (ours)", model: convitac, overrides: {model.conditioning: both, model.conditioning_source: learned}}
  - {name: "DINO layout, random frozen (ours)", model: convitac, encoder: dino, overrides: {model.conditioning_source: random_frozen}}
pairs:  # the paper's order (DINO > ViT > CNN), and DINO against the two controls
  - [DINO, ViT]
  - [ViT, CNN]
  - [DINO, CNN]
  - [DINO, "learned queries, no encoder (ours)"]
  - [DINO, "DINO layout, random frozen (ours)"]
paper:
  Baseline: {TaG: 79.3, FoS: 77.0, OFR: 50.7}
  CNN: {TaG: 84.2, FoS: 84.1, OFR: 52.4}
  ViT: {TaG: 84.3, FoS: 83.9, OFR: 56.5}
  DINO: {TaG: 86.3, FoS: 84.3, OFR: 59.9}
notes:
  - "Rows marked (ours) are controls: the same attention with learned queries (no contrastive encoder), and the DINO-layout encoder randomly initialised and frozen (no Stage 1). A gain of the CNN/ViT/DINO rows over Baseline is credited to the contrastive encoder only where it also beats these."
  - "Offline, DINO means DINO self-distillation of the ViT on the training frames before SimCLR (contrastive.dino_epochs); with a published DINO ViT-S/16 file pass --contrastive.weights."
