site_name: platoon-env
site_description: >-
  A PettingZoo environment of a heterogeneous vehicle platoon (cooperative adaptive cruise
  control) with the paper's distributed MRAC as the reference baseline for RL agents.
docs_dir: docs
# `mkdocs build --strict` (CI, .ci/run): every warning (a broken link, a docstring griffe cannot
# parse) fails the build.
strict: true
validation:
  links:
    anchors: warn
    unrecognized_links: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

nav:
  - Home: index.md
  - User guide:
      - The model: model.md
      - The environment: environment.md
      - Scenarios: scenarios.md
      - The MRAC baseline: mrac.md
      - Benchmark protocol: benchmark.md
      - Evaluate your own policy: evaluate-your-policy.md
      - RL libraries: rl-libraries.md
      - Realism effects: realism.md
      - Speed: speed.md
      - Security: security.md
  - API reference:
      - Overview: api/index.md
      - Environments: api/envs.md
      - Configuration and scenarios: api/config.md
      - Observations, plant and engine: api/engine.md
      - Metrics, recording, rendering: api/analysis.md
      - Benchmark suite and score: api/benchmark.md
      - Benchmark runner: api/benchmark-runner.md
      - Baselines: api/baselines.md
      - RL adapters: api/rl.md

extra_css:
  - stylesheets/extra.css

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_section_style: table
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            heading_level: 2
            members_order: source
            merge_init_into_class: true
            # signatures on their own lines, formatted (ruff) to 60 columns; the CSS wraps any
            # longer line at the column's edge
            separate_signature: true
            line_length: 60
            show_signature_annotations: true
            signature_crossrefs: false
            show_if_no_docstring: false
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.details
