site_name: uniada-sim
site_description: A closed-loop test bed for adversarial attacks on end-to-end driving policies
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Home: index.md
  - Reproducibility: reproducibility.md
  - Python API: api.md
  - Environments: environments.md
  - Agents: agents.md
  - Attacks: attacks.md
  - Frontier: frontier.md
  - Attacks in the world: world.md
  - Defences and the bench: robustness.md
  - Leaderboard: leaderboard.md
  - Your own policy, real clips: own-policy.md
  - Extending: extending.md
  - Layout: layout.md
  - Trust, reproducing, benchmarks: trust.md
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            docstring_style: sphinx
            show_root_heading: true
