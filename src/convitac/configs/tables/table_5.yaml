title: "Table V: fusion, each with and without CEC"
reference: Concat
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
  - {name: Add, model: convitac, overrides: {model.fusion: add, model.conditioning: none}}
  - {name: Add-Con, model: convitac, encoder: dino, overrides: {model.fusion: add}}
  - {name: "Add, learned queries (ours)", model: convitac, overrides: {model.fusion: add, model.conditioning: both, model.conditioning_source: learned}}
  - {name: "Add, random frozen E^c (ours)", model: convitac, encoder: dino, overrides: {model.fusion: add, model.conditioning_source: random_frozen}}
  - {name: Concat, model: convitac, overrides: {model.fusion: concat, model.conditioning: none}}
  - {name: Concat-Con, model: convitac, encoder: dino, overrides: {model.fusion: concat}}
  - {name: "Concat, learned queries (ours)", model: convitac, overrides: {model.fusion: concat, model.conditioning: both, model.conditioning_source: learned}}
  - {name: "Concat, random frozen E^c (ours)", model: convitac, encoder: dino, overrides: {model.fusion: concat, model.conditioning_source: random_frozen}}
  - {name: SWS, model: convitac, overrides: {model.fusion: sws, model.conditioning: none}}
  - {name: SWS-Con, model: convitac, encoder: dino, overrides: {model.fusion: sws}}
  - {name: "SWS, learned queries (ours)", model: convitac, overrides: {model.fusion: sws, model.conditioning: both, model.conditioning_source: learned}}
  - {name: "SWS, random frozen E^c (ours)", model: convitac, encoder: dino, overrides: {model.fusion: sws, model.conditioning_source: random_frozen}}
pairs:  # each fusion with CEC against itself without, and against the two controls
  - [Add-Con, Add]
  - [Add-Con, "Add, learned queries (ours)"]
  - [Add-Con, "Add, random frozen E^c (ours)"]
  - [Concat-Con, Concat]
  - [Concat-Con, "Concat, learned queries (ours)"]
  - [Concat-Con, "Concat, random frozen E^c (ours)"]
  - [SWS-Con, SWS]
  - [SWS-Con, "SWS, learned queries (ours)"]
  - [SWS-Con, "SWS, random frozen E^c (ours)"]
paper:
  Add: {TaG: 77.5, FoS: 77.4, OFR: 48.9}
  Add-Con: {TaG: 80.8, FoS: 82.5, OFR: 56.3}
  Concat: {TaG: 79.3, FoS: 77.0, OFR: 50.7}
  Concat-Con: {TaG: 86.3, FoS: 84.3, OFR: 59.9}
  SWS: {TaG: 78.2, FoS: 78.4, OFR: 48.3}
  SWS-Con: {TaG: 82.7, FoS: 81.9, OFR: 53.7}
notes:
  - "Rows marked (ours) are controls for each fusion's CEC row: learned queries (no contrastive encoder) and a random frozen encoder (no Stage 1)."
