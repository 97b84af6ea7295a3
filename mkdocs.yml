site_name: viscoimpact
site_description: Viscoelastic impact of a sphere on a half-space (Goloshchapov 2019) in JAX, with modulus fitting
docs_dir: docs
strict: true
theme:
  name: material
nav:
  - Getting started: index.md
  - Worked examples: examples.md
  - How-to:
      - Fit a CSV: fitting.md
      - Choose a method: accuracy.md
      - Rate-dependent materials: rate.md
      - Friction and oblique impacts: friction.md
      - Uncertainty and held parameters: plausible.md
      - Verdicts: verdicts.md
      - Batches, sensitivities and several processes: batches.md
      - From impacts to a DEM simulation: dem.md
  - Reference:
      - The model: model.md
      - The CSV schema: csv.md
      - API: api.md
      - Architecture: architecture.md
  - Design log: devdocs/design-log.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            members_order: source
markdown_extensions:
  - tables
  - admonition
validation:
  links:
    not_found: warn
    absolute_links: ignore
    unrecognized_links: ignore
