title: "Table IV: the conditioning modality"
reference: None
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
  - {name: None, model: convitac, overrides: {model.conditioning: none}}
  - {name: Vision, model: convitac, encoder: dino, overrides: {model.conditioning: vision}}
  - {name: Touch, model: convitac, encoder: dino, overrides: {model.conditioning: touch}}
  - {name: V+T, model: convitac, encoder: dino, overrides: {model.conditioning: both}}
  - {name: "V+T, learned queries (ours)", model: convitac, overrides: {model.conditioning: both, model.conditioning_source: learned}}
  - {name: "V+T, random frozen E^c (ours)", model: convitac, encoder: dino, overrides: {model.conditioning: both, model.conditioning_source: random_frozen}}
pairs:  # both modalities against one, and against the two controls
  - [V+T, Vision]
  - [V+T, Touch]
  - [V+T, "V+T, learned queries (ours)"]
  - [V+T, "V+T, random frozen E^c (ours)"]
paper:
  None: {TaG: 79.3, FoS: 77.0, OFR: 50.7}
  Vision: {TaG: 84.4, FoS: 82.8, OFR: 56.1}
  Touch: {TaG: 85.0, FoS: 82.2, OFR: 55.0}
  V+T: {TaG: 86.3, FoS: 84.3, OFR: 59.9}
notes:
  - "Rows marked (ours) are controls: learned queries (no contrastive encoder) and a random frozen encoder (no Stage 1), both conditioning on both modalities."
