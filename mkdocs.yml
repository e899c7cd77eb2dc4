site_name: flowbelief
site_description: Learned, non-Gaussian beliefs over a vehicle's state with conditional normalizing flows
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - Your own trajectories: own-data.md
  - Your own system: systems.md
  - Localization: localization.md
  - Command line: cli.md
  - Tasks and metrics: tasks.md
  - Trajectories: trajectories.md
  - Results: results.md
  - Scaling up: scaling.md
  - Speed: speed.md
  - Guarantees: guarantees.md
  - File formats: formats.md
  - Python API: api.md
  - Package layout: architecture.md
  - Development: development.md
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            show_signature_annotations: true
            separate_signature: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - tables
  - fenced_code
