title: "Table I: material, hardness and roughness classification, ConViTac against the baselines"
reference: ConViTac
chance: true
columns:
  synthetic:
    - {task: material, paper: TaG Category}
    - {task: hardness, paper: TaG Hard/Soft}
    - {task: roughness, paper: TaG Rough/Smooth}
  touch_and_go:
    - {task: material, paper: TaG Category}
    - {task: hardness, paper: TaG Hard/Soft}
    - {task: roughness, paper: TaG Rough/Smooth}
  objectfolder_real:
    - {task: material, paper: OFR Category}
    - {task: hardness, paper: OFR Hard/Soft}
    - {task: roughness, paper: OFR Rough/Smooth}
rows:
  - {name: VT CMC, model: vt_cmc}
  - {name: SSVTP, model: ssvtp}
  - {name: MViTac, model: mvitac}
  - {name: STAM, model: stam}
  - {name: VTFSA, model: vtfsa}
  - {name: ConViTac, model: convitac, encoder: dino}
  - {name: "ConViTac, learned queries (ours)", model: convitac, overrides: {model.conditioning: both, model.conditioning_source: learned}}
  - {name: "ConViTac, random frozen E^c (ours)", model: convitac, encoder: dino, overrides: {model.conditioning_source: random_frozen}}
  - {name: "VT CMC, random frozen trunk (ours)", model: vt_cmc, overrides: {probe.trunk: random}}
  - {name: "SSVTP, random frozen trunk (ours)", model: ssvtp, overrides: {probe.trunk: random}}
  - {name: "MViTac, random frozen trunk (ours)", model: mvitac, overrides: {probe.trunk: random}}
pairs:  # each self-supervised baseline against its probe on a random frozen trunk
  - [VT CMC, "VT CMC, random frozen trunk (ours)"]
  - [SSVTP, "SSVTP, random frozen trunk (ours)"]
  - [MViTac, "MViTac, random frozen trunk (ours)"]
paper:
  Chance: {TaG Category: 18.6, TaG Hard/Soft: 66.1, TaG Rough/Smooth: 56.3, OFR Category: 13.8, OFR Hard/Soft: 50.6, OFR Rough/Smooth: 49.0}
  VT CMC: {TaG Category: 68.6, TaG Hard/Soft: 87.1, TaG Rough/Smooth: 82.4, OFR Category: 29.5, OFR Hard/Soft: 59.8, OFR Rough/Smooth: 65.6}
  SSVTP: {TaG Category: 70.7, TaG Hard/Soft: 88.6, TaG Rough/Smooth: 83.6, OFR Category: 34.1, OFR Hard/Soft: 61.1, OFR Rough/Smooth: 74.3}
  MViTac: {TaG Category: 74.9, TaG Hard/Soft: 91.8, TaG Rough/Smooth: 84.1, OFR Category: 30.8, OFR Hard/Soft: 61.4, OFR Rough/Smooth: 70.7}
  STAM: {TaG Category: 52.6, TaG Hard/Soft: 88.9, TaG Rough/Smooth: 75.1, OFR Category: 40.4, OFR Hard/Soft: 67.0, OFR Rough/Smooth: 68.6}
  VTFSA: {TaG Category: 66.8, TaG Hard/Soft: 92.5, TaG Rough/Smooth: 82.2, OFR Category: 47.9, OFR Hard/Soft: 72.2, OFR Rough/Smooth: 74.1}
  ConViTac: {TaG Category: 86.3, TaG Hard/Soft: 94.3, TaG Rough/Smooth: 88.5, OFR Category: 59.9, OFR Hard/Soft: 77.2, OFR Rough/Smooth: 81.1}
notes:
  - "Rows marked (ours) are controls the paper does not have: CEC's attention with learned queries and no contrastive encoder, CEC with a randomly initialised frozen encoder (no Stage 1), and each self-supervised baseline's probe on a random frozen trunk (no pretraining)."
  - "The paper's TaG numbers of VT CMC, SSVTP and MViTac are MViTac's Table I (Tac+Vis rows), copied, not re-run; they are best test accuracy over probe epochs."
  - "The paper's chance row (TaG) is the Touch and Go paper's, not the majority class of the released lists (24.0 / 68.0 / 56.3); ours is the test split's majority class."
  - "Touch and Go's published split is by press segment within recordings (100 of 106 test recordings also occur in train)."
