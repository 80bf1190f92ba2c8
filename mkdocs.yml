# The documentation site: `pip install -e ".[docs]"`, then
#   mkdocs build --strict --site-dir "$(mktemp -d)"    (or `mkdocs serve`)
# The task pages (docs/envs/) are generated: python docs/_scripts/gen_task_pages.py --out docs/envs
# The API reference pages (api/*.md) are generated at build time by the hook below.
site_name: micropump-env
site_description: Colloidal micro-pumps (FCM particles in a spectral-element Navier-Stokes solver) as Gymnasium environments
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/_scripts/mkdocs_hooks.py   # on_files: the API reference pages
# only pages and images go into the site (runs and models live in results/)
exclude_docs: |
  *
  !*.md
  !*.png
  !*.svg
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            filters: public
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            show_submodules: false
nav:
  - Home: index.md
  - Leaderboard: leaderboard.md
  - Guides:
      - Architecture: architecture.md
      - Solver: solver.md
      - FCM particles: fcm.md
      - Pumps and environments: pumps.md
      - Agents: agents.md
      - Reinforcement learning: rl.md
      - Gradients and the torch backend: gradients.md
      - Thermal noise: thermal.md
      - Performance: performance.md
      - Reliability: reliability.md
  - Environments:
      - envs/index.md
      - PeristalticPump-v1: envs/PeristalticPump-v1.md
      - GearPump-v1: envs/GearPump-v1.md
      - PeristalticPumpCaseI-v0: envs/PeristalticPumpCaseI-v0.md
      - PeristalticPumpCaseIII-v0: envs/PeristalticPumpCaseIII-v0.md
      - PeristalticPumpCaseV-v0: envs/PeristalticPumpCaseV-v0.md
      - PeristalticPumpThermal-v0: envs/PeristalticPumpThermal-v0.md
      - PeristalticPumpRandomized-v0: envs/PeristalticPumpRandomized-v0.md
      - PeristalticPumpRandomizedCaseV-v0: envs/PeristalticPumpRandomizedCaseV-v0.md
      - Deprecated ids:
          - PeristalticPump-v0: envs/PeristalticPump-v0.md
          - GearPump-v0: envs/GearPump-v0.md
          - PeristalticPumpCaseIV-v0: envs/PeristalticPumpCaseIV-v0.md
  - API reference:
      - solvers: api/solvers.md
      - micropump_env: api/micropump_env.md
      - agents: api/agents.md
