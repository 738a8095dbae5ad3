# The documentation site: `make docs` (mkdocs build --strict) writes it to site/.
site_name: mobile-nn
site_description: Neural trajectory-tracking control of a differential-drive robot, in PyTorch
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# a broken link or anchor fails the strict build
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      # README sections shared with these pages (the paper table, how it works, the
      # robot loop) are included from the README, so there is one copy of each
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            # parameters documented in groups ("L, Ts: ...") and without types are the
            # house style of the docstrings, not errors
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: false
            members_order: source
            filters: ["!^_"]

nav:
  - Home: index.md
  - Paper vs this project: paper.md
  - Using it:
      - Configuration: configuration.md
      - Outputs: outputs.md
      - Evaluation and scenarios: evaluation.md
      - Baselines and comparison: baselines.md
      - Sweeps and populations: sweeps.md
  - Deployment and Gymnasium:
      - Deployment: deployment.md
      - Gymnasium: gymnasium.md
  - Engineering:
      - Performance: performance.md
      - Reliability: reliability.md
      - Architecture: architecture.md
      - Dependencies: dependencies.md
      - Known gaps: known-gaps.md
  - API reference:
      - api/index.md
      - mobile_nn.models: api/models.md
      - mobile_nn.members: api/members.md
      - mobile_nn.lm: api/lm.md
      - mobile_nn.optim: api/optim.md
      - mobile_nn.identification: api/identification.md
      - mobile_nn.control: api/control.md
      - mobile_nn.pipeline: api/pipeline.md
      - mobile_nn.robot: api/robot.md
      - mobile_nn.signals: api/signals.md
      - mobile_nn.trajectories: api/trajectories.md
      - mobile_nn.scenarios: api/scenarios.md
      - mobile_nn.tracking: api/tracking.md
      - mobile_nn.baselines: api/baselines.md
      - mobile_nn.evaluation: api/evaluation.md
      - mobile_nn.policy: api/policy.md
      - mobile_nn.envs: api/envs.md
