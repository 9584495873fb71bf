# The documentation site: the topic pages of docs/, the results pages that
# docs/render_results.py generates from experiments/measurements/*.json, and an API reference
# that mkdocstrings reads from the docstrings (static analysis by griffe: nothing is imported).
# `mkdocs build --strict` fails on a broken link, an unresolved cross-reference or a docstring
# griffe cannot parse; tests/test_docs.py runs it.
site_name: storm_jax
site_description: Joint-space sampling-based MPC for robot manipulators, in JAX
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            show_signature_annotations: true
            merge_init_into_class: true
nav:
  - Home: index.md
  - Guide:
      - The controller: controller.md
      - Robots: robots.md
      - Tasks: tasks.md
      - Plants and the closed loop: plants.md
      - Faults and the soak: faults.md
      - On a real robot: franka.md
      - Collision avoidance: collision.md
      - Perception: perception.md
      - Control quality: control-quality.md
      - Controllers compared: baselines.md
      - Performance: performance.md
      - Tuning for a latency budget: tuning.md
      - The live viewer: viewer.md
      - Experiments: experiments.md
      - Design decisions: decisions.md
      - Dependencies: dependencies.md
  - Results:
      - Overview: results/index.md
      - Reaching benchmark: results/benchmark.md
      - CPU step: results/cpu-step.md
      - GPU: results/gpu.md
      - Tasks: results/tasks.md
      - Perception: results/perception.md
      - Tuning studies: results/tuning.md
      - Franka bridge: results/franka.md
      - Soak with faults: results/soak.md
  - API reference:
      - storm_jax: api/index.md
      - Controller: api/controller.md
      - Robot: api/robot.md
      - World: api/world.md
      - Costs: api/costs.md
      - Tasks: api/tasks.md
      - Learned models: api/learned.md
      - Perception: api/perception.md
      - Baselines and IK: api/baselines.md
      - Plants (sim): api/sim.md
      - Building blocks: api/blocks.md

exclude_docs: |
  render_results.py
