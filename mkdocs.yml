site_name: viscoimpact
site_description: Viscoelastic impact of a sphere on a half-space (Goloshchapov 2019) in JAX, with modulus fitting
docs_dir: docs
strict: true
theme:
  name: material
nav:
  - Getting started: index.md
  - The CSV schema: csv.md
  - The model: model.md
  - Methods and accuracy: accuracy.md
  - Fitting and identifiability: fitting.md
  - Plausible answers: plausible.md
  - Verdicts: verdicts.md
  - Rate-dependent materials: rate.md
  - Sensitivities and batches: batches.md
  - Architecture: architecture.md
  - API: api.md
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
