# `make docs` builds this site into site/ with `mkdocs build --strict` (every warning is an error).
site_name: Delay-attack testbed
site_description: Detect and stress-test delay injection attacks on feedback loops
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - search.highlight
nav:
  - Home: index.md
  - User guide: guide.md
  - The default board: leaderboard.md
  - Design and time conventions: design.md
  - Benchmark definitions: benchmark.md
  - Driver model and loop populations: driver_model.md
  - Plant zoo:
      - plants/index.md
      - The detectors on every plant: plants/board.md
      - Car (the paper's): plants/car.md
      - Longitudinal vehicle: plants/longitudinal_vehicle.md
      - DC motor: plants/dc_motor.md
      - Quadruple tank: plants/quadruple_tank.md
      - Inverted pendulum: plants/inverted_pendulum.md
  - Environments: environments.md
  - Benchmarks (speed): benchmarks.md
  - Reports:
      - Reproduction of the paper: reproduction.md
      - Adversarial stress test: stress_test.md
      - "Adversarial stress test on the nominal loop (suite v3)": stress_test_v3.md
      - Learned detectors: learned_detectors.md
      - "Learned detectors on the nominal loop (suite v3)": learned_detectors_v3.md
      - "Learned detectors: what was tried": learned_detectors_tried.md
  - API reference:
      - delay_env: api/delay_env.md
      - delay_env.envs: api/envs.md
      - detectors: api/detectors.md
      - agents: api/agents.md
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: public
            show_if_no_docstring: false
            heading_level: 2
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
