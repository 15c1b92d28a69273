# The documentation site: `mkdocs serve` (the README's Quickstart) or `mkdocs build --strict` (CI).
site_name: ecc_jax
site_description: Parametric image alignment by ECC maximization, in JAX
docs_dir: docs

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

exclude_docs: |
  /reference.py
  /notebooks/data/

hooks:
  - docs/reference.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Choosing a method: methods.md
      - Large motions: large-motions.md
      - Gradients through the alignment: gradients.md
      - Error bars: uncertainty.md
      - Stacks: stacks.md
      - Non-rigid alignment: patches.md
      - Command line: cli.md
      - Reproducing the paper: paper.md
      - Migrating from OpenCV: opencv.md
      - Performance: performance.md
      - Architecture: architecture.md
  - Notebooks:
      - Quickstart: notebooks/quickstart.ipynb
      - Stabilising a stack: notebooks/stabilisation.ipynb
      - Differentiable alignment: notebooks/differentiable_alignment.ipynb
      - Non-rigid drift: notebooks/nonrigid.ipynb
      - The paper's claims, checked: notebooks/paper_reproduction.ipynb
  - API reference:
      - Overview: api/index.md
      - Alignment: api/align.md
      - Methods: api/methods.md
      - Motion models and warps: api/warps.md
      - Sampling and filters: api/sampling.md
      - Translation search: api/search.md
      - Stacks: api/stacks.md
      - Non-rigid alignment: api/patches.md
      - The paper's experiments: api/experiments.md
      - The Gram pass and its kernel: api/gram.md
      - Synthetic examples: api/synthetic.md

plugins:
  - search
  - mkdocs-jupyter:
      # DOCS_EXECUTE_NOTEBOOKS=false skips running them (a quick local preview).
      execute: !ENV [DOCS_EXECUTE_NOTEBOOKS, true]
      allow_errors: false
      include_source: true
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
              returns_multiple_items: false
            extensions:
              - docs/reference.py:SphinxRoles
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            show_if_no_docstring: true
            docstring_section_style: list

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
