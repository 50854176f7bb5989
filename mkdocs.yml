site_name: rmp-envs
site_description: RMPfusion policies, gymnasium environments and an imitation benchmark
docs_dir: docs
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Environments:
      - envs/index.md
      - 2d1level: envs/2d1level.md
      - 2d2level: envs/2d2level.md
      - FrankaObstacle: envs/franka.md
  - The RMP library: rmp.md
  - Benchmark protocol and metrics: protocol.md
  - Results: results.md
  - "Fidelity: the paper beside ours": fidelity.md
  - Extending: extending.md
  - Design notes:
      - design/index.md
      - Fine-tuning with PPO: design/finetune.md
      - MLP baselines: design/baselines.md
      - Lyapunov allowance: design/lyapunov.md
      - Batched envs on an accelerator: design/accelerator.md
      - The RMP core's memory layout: design/core-layout.md
  - API reference:
      - policies: api/policies.md
      - policies.rmp: api/rmp.md
      - rmp_envs: api/rmp_envs.md
      - benchmarks: api/benchmarks.md
  - Changelog: changelog.md
