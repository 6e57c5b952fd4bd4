site_name: msbot
site_description: Record, label, review and learn from multi-sensory robot demonstrations (MS-Bot, CoRL 2024)
docs_dir: docs
site_dir: site
exclude_docs: |
  *.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Recording: recording.md
  - Annotating: annotating.md
  - Labelling: labelling.md
  - Training and evaluation:
      - Training and evaluation: training.md
      - Paper table: paper-table.md
      - Research log: policy-log.md
  - Import and export: import-export.md
  - Formats: formats.md
  - Benchmarks: benchmarks.md
  - Command line: cli.md
markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
# broken links and anchors fail `mkdocs build --strict` (tests/test_docs.py)
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
