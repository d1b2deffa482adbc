site_name: paco
site_description: Parameter-compositional multi-task and continual reinforcement learning on Meta-World
# The built site goes outside the sources and is ignored by git (.gitignore: site/).
site_dir: site
docs_dir: docs
# Every broken link, anchor or page left out of the nav fails `mkdocs build --strict`.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks.py
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
nav:
  - Home: index.md
  - Get started: get-started.md
  - Commands:
      - paco train: commands/train.md
      - paco eval: commands/eval.md
      - paco extend: commands/extend.md
      - paco analyze: commands/analyze.md
      - paco bench: commands/bench.md
      - paco sweep: commands/sweep.md
  - Using paco:
      - Shipped bases: bases.md
      - Presets: presets.md
      - Meta-World tasks and rewards: metaworld.md
      - Training curves: training-curves.md
      - The run folder: run-folder.md
      - From Python: python.md
  - Background:
      - The official code's settings: official-settings.md
      - Reproducibility and CPU kinds: reproducibility.md
      - Speed on a CPU: cpu-speed.md
  - Development:
      - Design and code map: design.md
      - Adding a network: adding-a-network.md
      - Tests: tests.md
