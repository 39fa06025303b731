site_name: CDRLOA
site_description: Deep-RL obstacle avoidance for underactuated marine vessels, as FMUs, a Gymnasium environment, ONNX, C and a closed-loop validator
repo_name: cdrloa
docs_dir: docs
site_dir: build/site
strict: true
exclude_docs: |
  hooks/
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
hooks:
  - docs/hooks/generate.py
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            show_source: false
            show_root_heading: true
            docstring_style: google
            members_order: source
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - The vessel plant and its FMU: guides/plant.md
      - The environment: guides/environment.md
      - Training: guides/training.md
      - Export (ONNX, C, controller FMU): guides/export.md
      - The embedded kit: guides/embedded-kit.md
      - Closed-loop validation: guides/validation.md
      - Co-simulation, SSP and libcosim: guides/cosim.md
      - The pytest plugin: pytest-plugin.md
      - More cores, more machines: guides/distributed.md
  - Reference:
      - Command line: reference/cli.md
      - Configuration keys: reference/config.md
      - FMU variables and errors: reference/fmu.md
      - Exit status and errors: reference/errors.md
      - Files and formats: reference/formats.md
      - Python API: reference/api.md
  - Results:
      - The shipped avoidance policy: results/avoid.md
      - Reproduction of the paper: results/reproduction.md
      - Benchmarks: results/benchmarks.md
      - Research studies: results/research.md
  - Changelog: changelog.md
