title: "Table II: grasp-outcome prediction, ConViTac against the baselines"
reference: ConViTac
chance: true
columns:
  synthetic:
    - {task: grasp, paper: FoS}
  feeling_of_success:
    - {task: grasp, paper: FoS}
rows:
  - {name: VT CMC, model: vt_cmc}
  - {name: SSVTP, model: ssvtp}
  - {name: MViTac, model: mvitac}
  - {name: STAM, model: stam}
  - {name: Calandra et al., model: calandra}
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
  Chance: {FoS: 50.8}
  VT CMC: {FoS: 56.3}
  SSVTP: {FoS: 59.9}
  MViTac: {FoS: 60.3}
  STAM: {FoS: 80.0}
  Calandra et al.: {FoS: 73.1}
  VTFSA: {FoS: 78.1}
  ConViTac: {FoS: 84.3}
notes:
  - "Rows marked (ours) are controls the paper does not have (see Table I's note)."
  - "VT CMC 56.3, MViTac 60.3 and Calandra 73.1 equal MViTac's Table II (copied, not re-run); SSVTP 59.9 presumably too."
  - "MViTac's Feeling of Success split is 32 train / 8 test objects (its create_dataset.ipynb), not '40 objects'."
