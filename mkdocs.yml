# The documentation site: `pip install -e '.[docs]'`, then `mkdocs serve` (or
# `mkdocs build --strict`, which tests/test_docs.py runs).
site_name: jaxcmsd
site_description: Identify and control nonlinear systems with Kronecker-power polynomial models, in JAX.
repo_name: jaxcmsd
strict: true
docs_dir: docs
edit_uri: ""

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.suggest
    - toc.follow
  palette:
    - scheme: default
      primary: white
      accent: amber
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      primary: black
      accent: amber
      toggle:
        icon: material/weather-sunny
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: "¤"
      toc_depth: 3
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocs-jupyter:
      execute: false
      include_source: true
      ignore_h1_titles: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          inventories: []
          options:
            # Constants and fields documented by their source (a string after the
            # assignment, or a `#:` comment above it), not by their value's type;
            # overriding methods by the method they override; bases by public paths.
            extensions:
              - tools/griffe_docstrings.py:SourceDocstrings
            # The docstrings are Markdown with **Arguments:**/**Returns:**/**Raises:**
            # sections, as equinox's and diffrax's.
            docstring_style: null
            # Import the package (jaxtyping annotations, equinox modules, re-exports).
            force_inspection: true
            heading_level: 3
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_bases: true
            show_if_no_docstring: true
            show_root_full_path: true
            show_root_heading: true
            show_signature_annotations: true
            show_source: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            signature_crossrefs: false
            filters: ["!^_", "^__call__$"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Concepts: guides/concepts.md
      - Your own system: guides/your-own-system.md
      - Identification from states: guides/identification.md
      - Input-output models (NARX): guides/input-output.md
      - Gray-box fitting: guides/greybox.md
      - Control design: guides/control-design.md
      - Output feedback and adaptive control: guides/output-feedback.md
      - Sweeps, sharding, streaming, checkpoints: guides/sweeps.md
      - The command line: guides/command-line.md
      - Bad input and statuses: guides/bad-input.md
      - Precision, compilation and speed: guides/precision-and-speed.md
      - Extending jaxcmsd: guides/extending.md
  - Examples:
      - Your own system: examples/04_your_own_system.ipynb
      - The paper's plant: examples/00_plant.ipynb
      - Identification: examples/01_identification.ipynb
      - Control: examples/02_control.ipynb
      - Tuning Q and R: examples/03_tuning.ipynb
      - The Silverbox: examples/05_silverbox.ipynb
      - Gray-box fitting: examples/06_greybox.ipynb
      - Adaptive LQR: examples/07_adaptive.ipynb
  - API reference:
      - api/index.md
      - Systems: api/systems.md
      - Simulation: api/simulation.md
      - Data and signals: api/data.md
      - Polynomial models: api/models.md
      - Identification: api/identification.md
      - Metrics: api/metrics.md
      - NARX: api/narx.md
      - Subspace identification: api/subspace.md
      - Gray-box: api/greybox.md
      - Control design: api/control.md
      - Estimation: api/estimation.md
      - Controllers: api/controllers.md
      - Rollouts: api/rollouts.md
      - Sweeps: api/sweeps.md
      - Tuning: api/tuning.md
      - Statuses: api/statuses.md
      - Files: api/files.md
      - Plotting: api/plotting.md
      - Compilation cache: api/cache.md
      - The paper (jaxcmsd.paper): api/paper.md
      - Command line (jaxcmsd.cli): api/cli.md
  - The paper:
      - paper/index.md
      - Errata: ERRATA.md
  - Benchmarks: benchmarks.md
  - Contributing:
      - contributing.md
      - "The bad-input rule": ERRORS.md
  - Changelog: changelog.md
