site_name: teletune
site_description: Teleoperation and live controller tuning for robot arms, with the laws of a thesis on redundant manipulators
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: sphinx
            show_source: false
            members_order: source
            show_submodules: false
nav:
  - Home: index.md
  - Set-up: setup.md
  - Architecture: architecture.md
  - Robots: robots.md
  - Models and their corrections: model-notes.md
  - The laws (Chapters 3-6): laws.md
  - Thesis equations in the code: equations.md
  - Teleoperation (Chapters 7-8): teleoperation.md
  - Simulator: simulator.md
  - Scenarios: scenarios.md
  - Batches: batches.md
  - REST API: rest.md
  - Realtime worker and safety: realtime.md
  - The Omni: omni.md
  - Dashboard: dashboard.md
  - Testing: testing.md
  - Benchmarks: benchmarks.md
  - Approximations and limits: limits.md
  - Changelog: changelog.md
  - API reference:
      - robots: reference/robots.md
      - controllers: reference/controllers.md
      - sim: reference/sim.md
      - scenarios: reference/scenarios.md
      - server: reference/server.md
      - teletune: reference/teletune.md
