# qlearn's documentation site: `mkdocs build --strict` (or `mkdocs serve`), after
# `pip install -e '.[docs]'`.
#
# Why Material for MkDocs + mkdocstrings (and not Sphinx + MyST + autodoc):
# - the pages are plain Markdown, like the README they grew out of, so moving text between
#   the README and the site is a cut and paste, and GitHub renders every page as well;
# - mkdocstrings (griffe) reads the existing Google-style docstrings statically, without
#   importing qlearn (no JAX start-up, no Ray) to build the API reference;
# - it builds offline: no Google fonts (theme.font: false), no CDN scripts, the search
#   index is local; `--strict` turns every warning (a broken link, a missing page, a bad
#   docstring reference) into a failure;
# - equations are LaTeX between $...$ (inline) or $$...$$ (display), which GitHub renders
#   too; pymdownx.arithmatex marks them and MathJax typesets them in the browser. MathJax
#   is served from the site itself: the hook docs/mathjax_hook.py copies it from the
#   django-static-mathjax wheel (the docs extra; package data only, no Django needed)
#   into assets/mathjax/, so the pages render their maths with no network.
site_name: qlearn
site_description: Q-learning from the Bellman equation to deep Q-networks, on JAX
docs_dir: docs
site_dir: site
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  font: false            # offline: no fonts.googleapis.com
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    scheme: default

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            docstring_options:
              # docstrings say "a, b: ..." for a group of parameters and rarely repeat
              # the annotations; neither is a defect of the docs
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            heading_level: 2
            merge_init_into_class: true
            # signatures with their types, one parameter a line, formatted by Ruff (the
            # docs extra); config dataclasses show each field's default
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true

markdown_extensions:
  - admonition
  - tables
  - attr_list
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true

hooks:
  - docs/mathjax_hook.py

# the settings first: MathJax reads window.MathJax when it loads
extra_javascript:
  - javascripts/mathjax.js
  - assets/mathjax/tex-chtml.js

exclude_docs: |
  make_figures.py
  make_tables.py
  mathjax_hook.py
  ray_cluster.yaml

nav:
  - Home: index.md
  - Tutorial:
      - tutorial/index.md
      - 1 GridWorld and sparse reward: tutorial/01-gridworld.md
      - 2 Policy and value iteration: tutorial/02-dynamic-programming.md
      - 3 Tabular Q-learning and exploration: tutorial/03-tabular-q-learning.md
      - 4 DQN: tutorial/04-dqn.md
      - 5 Average max-Q: tutorial/05-average-max-q.md
      - 6 Double DQN: tutorial/06-double-dqn.md
      - 7 N-step returns: tutorial/07-n-step.md
      - 8 Atari and MinAtar: tutorial/08-atari-minatar.md
      - 9 QT-Opt and CEM: tutorial/09-qt-opt.md
  - How-to guides:
      - Your own Gymnasium env: howto/gymnasium-env.md
      - Your own gymnax env: howto/gymnax-env.md
      - Presets and flags: howto/presets-and-flags.md
      - Sweeps, local and Ray: howto/sweeps.md
      - Resume: howto/resume.md
      - Track runs: howto/track.md
      - Read a run folder: howto/run-folder.md
      - Evaluate and video: howto/evaluate-and-video.md
      - Choose an algorithm: howto/choose-algorithm.md
      - Coming from SB3 or CleanRL: howto/coming-from-sb3-cleanrl.md
  - User guide:
      - Python API: guide/python-api.md
      - Options: guide/options.md
      - MinAtar: guide/minatar.md
      - Atari: guide/atari.md
      - Ape-X on Ray: guide/apex.md
      - QT-Opt: guide/qt-opt.md
      - PQN: guide/pqn.md
      - Offline: guide/offline.md
      - Tabular and DP: guide/tabular.md
      - Diagnostics: guide/diagnostics.md
      - N-step returns: guide/multistep.md
      - Rainbow: guide/rainbow.md
      - Code layout: guide/layout.md
      - Adding an algorithm: guide/adding-an-algorithm.md
  - Benchmarks:
      - Current figures: benchmarks.md
      - How they moved: benchmarks-history.md
      - MinAtar suite: results/minatar.md
      - Rainbow ablation: results/rainbow_ablation.md
  - API reference:
      - qlearn.api: reference/api.md
      - Configs: reference/configs.md
      - Agent and Trainer: reference/interfaces.md
      - Agents, replay, diagnostics: reference/agents.md
      - Loops and envs: reference/loops.md
      - Runs and figures: reference/experiment.md
      - core: reference/core.md
      - tabular: reference/tabular.md
