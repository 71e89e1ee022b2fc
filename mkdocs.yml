site_name: torchparse
site_description: Articulated pose estimation with tree-structured CRFs (pictorial structures) in PyTorch
docs_dir: docs
site_dir: site
strict: true
nav:
  - Home: index.md
  - Using torchparse: usage.md
  - Results: results.md
  - Reading the pose off the posterior: decoding.md
  - Design: design.md
  - Conventions and inference paths: conventions.md
  - Performance: performance.md
  - What the tests check: testing.md
  - API reference:
      - Grad mode and caches: api/gradmode.md
      - Tree CRF core: api/core.md
      - Unary terms and features: api/unary.md
      - Models and parsing: api/parsing.md
      - Data: api/data.md
      - Learning: api/learning.md
      - Evaluation: api/evaluation.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            merge_init_into_class: true
