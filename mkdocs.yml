# The documentation site: `make docs` (mkdocs build --strict -> site/), `make docs-serve`.
# Why MkDocs + Material + mkdocstrings: docs/about.md.
site_name: safe-formation
site_description: SL-DMPC for safe multi-robot formation control (ICRA 2022), a PettingZoo formation env and baselines
docs_dir: docs
site_dir: site
strict: true

# docs/_gen holds the build-time page generator, not pages
exclude_docs: |
  /_gen/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    - scheme: default

markdown_extensions:
  - tables
  - admonition
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.details

# Every link is checked: a broken page link or anchor is a warning, and --strict makes it an error.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - gen-files:
      scripts:
        - docs/_gen/gen_pages.py
  - literate-nav:
      nav_file: SUMMARY.md
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: google
            # Sphinx roles (:class:`X`) in the docstrings become cross-references (docs/_gen/sphinx_roles.py)
            extensions:
              - docs/_gen/sphinx_roles.py:SphinxRoles
            docstring_options:
              # the signatures carry the types where the code has them; a docstring need not repeat them
              warn_missing_types: false
              # parameters that share a description are documented together ("theta_r, v_r: ..."), which
              # griffe reads as one name missing from the signature
              warn_unknown_params: false
              # a Returns section is one description (some are bullet lists), not one item per line
              returns_multiple_items: false
            show_source: false
            show_root_heading: true
            heading_level: 1
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: true
            show_signature_annotations: true
            separate_signature: false
            merge_init_into_class: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - The environment: environment.md
      - The RL view and the vector env: rl.md
      - SL-DMPC: sldmpc.md
      - Baselines and comparison: baselines.md
      - Scenario families, sweeps and Ray: sweeps.md
      - Large formations: large-formations.md
      - Architecture and extending: architecture.md
  - Results:
      - Reproducing the paper: reproducing.md
      - "sldmpc reproduce: results.md": reproduce_results.md
      - "mixed sweep: results.md": sweep_mixed_results.md
      - "clutter sweep: results.md": sweep_clutter_results.md
      - Benchmarks: benchmarks.md
      - "RL baselines: rl_marl_table.md": rl_marl_table.md
  - Reference:
      - Command line: reference/cli.md
      - metrics.json: metrics.md
      - Errors: errors.md
      - Implementation spec: spec.md
      - API: reference/api/
  - Decisions and deviations: decisions.md
  - Changelog (earlier revisions):
      - changelog.md
      - "reproduce, μ = 1 + terminal stop (not kept)": reproduce_mu1_terminal_stop.md
  - About these docs: about.md
