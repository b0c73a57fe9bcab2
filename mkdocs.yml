site_name: gem_jax
site_description: Relative pose of non-central and multi-camera systems with the generalized essential matrix, in JAX.
repo_name: gem_jax
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            members_order: source
            docstring_style: google
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            heading_level: 3

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Conventions: conventions.md
  - Which estimator to use: estimators.md
  - Batching and devices: batching.md
  - Gradients: gradients.md
  - Learning through the estimator: learning.md
  - Interoperability: interop.md
  - Verify a COLMAP rig project: colmap.md
  - The paper in code: paper.md
  - Reliability: reliability.md
  - Benchmarks:
      - Overview: benchmarks/index.md
      - Noise sweep: benchmarks/noise_sweep.md
      - Robust estimation: benchmarks/robust_benchmark.md
      - Learned weights: benchmarks/learned_weights.md
      - "COLMAP rig: 4 cameras": benchmarks/colmap_rig.md
      - "COLMAP rig: 2 cameras": benchmarks/colmap_rig_2cams.md
      - "COLMAP verification": benchmarks/colmap_verification.md
      - Speed: benchmarks/benchmark.md
      - Fuzzing: benchmarks/fuzz.md
      - Scaling: benchmarks/scaling.md
      - Program size: benchmarks/program_size.md
  - Design notes: design.md
  - FAQ: faq.md
  - API reference:
      - gem_jax: api/gem_jax.md
      - gem_jax.sim: api/sim.md
      - gem_jax.colmap: api/colmap.md
  - Changelog: changelog.md
