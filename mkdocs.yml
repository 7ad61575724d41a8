site_name: hapg
site_description: >-
  Hessian Aided Policy Gradient (Shen et al., ICML 2019) and eight variance-reduced methods of
  its family, on one recursion, with an exact Rust core.
docs_dir: docs
# The Griffe extension is build code for the API pages, not a page.
exclude_docs: |
  /_ext/
# Under --strict, any of these fails the build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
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

extra_css:
  - stylesheets/extra.css

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            # hapg's docstrings are prose with reST habits (``code``, :func: roles, :: blocks,
            # simple tables), not sections of a Google or NumPy style: the extension turns
            # them into Markdown, and no section parser runs over them.
            extensions:
              - docs/_ext/rst_docstrings.py:RstDocstrings
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Training: guide/training.md
      - The run folder: guide/run-folder.md
      - Resuming: guide/resuming.md
      - Your own env: guide/custom-env.md
      - Studies: guide/studies.md
      - Diagnostics: guide/diagnostics.md
      - TensorBoard: guide/tensorboard.md
      - The policy core: guide/policy-core.md
  - Algorithms: algorithms.md
  - API reference:
      - api/index.md
      - Algorithms: api/algorithms.md
      - Configuration: api/config.md
      - Sampling: api/sampling.md
      - Policies: api/policies.md
      - Estimators: api/estimators.md
      - Studies: api/studies.md
  - Performance: performance.md
  - Results:
      - results.md
      - The family study's report: results/family-study-report/results.md
      - How each estimator behaved: results/family-study-report/estimators.md
      - Study protocol: study-protocol.md
  - Correctness: correctness.md
  - Development: development.md
  - Changelog: changelog.md
