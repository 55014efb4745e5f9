site_name: convitac
site_description: Visual-tactile representation learning - ConViTac, its baselines, real and synthetic data
repo_name: convitac
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            show_if_no_docstring: false
            filters: ["!^_"]
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: info
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Data:
      - The synthetic worlds: data/synthetic.md
      - Your own robot data: data/robot.md
      - The paper's real datasets: data/real.md
  - Models:
      - ConViTac: models/convitac.md
      - Baselines: models/baselines.md
      - Pretrained tactile encoders: models/tactile-encoders.md
  - Training and the evidence protocol: training.md
  - Tuning: tuning.md
  - Reports:
      - What we found: reports/index.md
      - Study, world v3: reports/study-v3.md
      - Label efficiency: reports/label-efficiency.md
      - The sim world: reports/sim.md
      - Tables I-V: reports/tables.md
      - The CEC default: reports/cec-default.md
      - Fair comparison: reports/fair-comparison.md
      - Modality use: reports/modality-use.md
      - Alignment: reports/alignment.md
  - Explain: explain.md
  - Use a trained model: deploy.md
  - On a robot: on-a-robot.md
  - Performance: performance.md
  - Running on a cluster: cluster.md
  - Design notes and decisions: design.md
  - Contributing: contributing.md
  - Reference:
      - Command line: reference/cli.md
      - Python API: reference/api.md
