# The documentation site: `make docs` builds it into site/ with warnings as errors (a broken
# link or a missing reference fails the build); `make docs-serve` previews it. Every code
# example on these pages runs in tests/test_docs.py.
site_name: marl_drive
site_url: https://marl-drive.github.io/marl_drive/
site_description: Multi-agent reinforcement learning for driving in real SUMO traffic, on the PyTorch RL stack
repo_url: https://github.com/marl-drive/marl_drive
edit_uri: edit/main/docs/
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |  # a study's findings.md is the source of its report's first section, not a page
  results/*/findings.md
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
    - content.code.copy
    - search.suggest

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
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            merge_init_into_class: true

nav:
  - Getting started: index.md
  - Environments:
      - Scenarios: environments/scenarios.md
      - Observations: environments/observations.md
      - Actions: environments/actions.md
      - Events and rewards: environments/events-rewards.md
      - Scenes and respawn: environments/scenes.md
  - Training:
      - Algorithms: training/algorithms.md
      - Configuration keys: training/configs.md
      - Custom losses: training/custom-losses.md
  - Zoo and bubbles:
      - Social agent zoo: zoo.md
      - Bubbles: bubbles.md
  - Scaling study: study.md
  - Running on a cluster: cluster.md
  - Other libraries: interop.md
  - Recording and the viewer:
      - Recording: recording.md
      - Viewer: viewer.md
  - Benchmarks and results:
      - Benchmarks: benchmarks.md
      - Results: results.md
  - Architecture: architecture.md
  - Results of the scaling study:
      - Intersection: results/scaling_intersection/report.md
      - Merge: results/scaling_merge/report.md
      - Merge, MAPPO: results/scaling_merge_mappo/report.md
      - Merge, MAPPO, per-ego parameters: results/scaling_merge_mappo_independent/report.md
      - Merge, 200k frames: results/scaling_merge_long/report.md
      - Merge, 200k frames, annealed rate: results/scaling_merge_anneal/report.md
      - Merge, 200k frames, a third of the rate: results/scaling_merge_lr1e4/report.md
      - Merge, 200k frames, sampled evaluation: results/scaling_merge_sampled/report.md
  - API reference:
      - marl_drive: api/index.md
      - Environments: api/envs.md
      - Scenarios: api/scenarios.md
      - Training: api/train.md
      - Collectors: api/collectors.md
      - Models and losses: api/models.md
      - Zoo and policies: api/zoo.md
      - Interoperability: api/interop.md
      - Recording and replay: api/replay.md
      - Evaluation: api/eval.md
