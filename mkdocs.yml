# The documentation site: `make docs` builds it into site/; `make test` builds it with
# --strict, so a broken link or a missing API reference fails CI.
site_name: rlfoundations
site_description: The foundations of reinforcement learning, exact and sampled.
docs_dir: docs
site_dir: site
exclude_docs: |
  hooks.py
  griffe_docstrings.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      primary: indigo
      toggle: {icon: material/brightness-4, name: Light mode}

# docs/hooks.py: executes the notebooks (or reuses fresh executed copies: build/notebooks/
# at full size, build/small/notebooks/ under RLF_NOTEBOOK_SIZE=small, as make test's build)
# and adds them to the site; copies MathJax into site/assets/mathjax/.
hooks:
  - docs/hooks.py

plugins:
  - search
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      no_prompt: true
      execute: false        # docs/hooks.py hands over notebooks already executed
      allow_errors: false
      cache: false
      include_source: true  # a download link to the .ipynb
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            # The docstrings are plain text; docs/griffe_docstrings.py keeps their layout.
            extensions:
              - docs/griffe_docstrings.py:PlainTextDocstrings
            docstring_style: null
            show_source: true
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            filters: ["!^_"]
            heading_level: 2

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:    # docs/changelog.md includes the repository's CHANGELOG.md
      base_path: ["."]
      check_paths: true

extra_css:
  - stylesheets/extra.css

extra_javascript:
  - javascripts/mathjax.js
  - assets/mathjax/tex-chtml.js

nav:
  - Home: index.md
  - The lesson:
      - lesson/index.md
      - 71.1 Markov decision processes: lesson/mdp.md
      - 71.2 Policies: lesson/policies.md
      - 71.3 Value functions: lesson/value-functions.md
      - 71.4 Bellman equations: lesson/bellman.md
      - 71.5 Policy gradient and REINFORCE: lesson/policy-gradient.md
      - Exercises: lesson/exercises.md
  - Notebooks:
      - notebooks/index.md
      - notebooks/01-mdp-policies-values.ipynb
      - notebooks/02-bellman-optimality.ipynb
      - notebooks/03-policy-gradient-reinforce.ipynb
      - notebooks/04-return-normalization.ipynb
      - notebooks/05-gaussian-policy-pendulum.ipynb
      - notebooks/06-rlhf-miniature.ipynb
      - notebooks/07-td-learning.ipynb
      - notebooks/08-tune-and-report.ipynb
  - Guides:
      - Tabular MDPs: mdp.md
      - Tabular TD learning: td.md
      - Off-policy (DQN, SAC, TD3): offpolicy.md
      - Exercise 4, REINFORCE and RLHF: rlhf.md
      - Tuning and reporting: tune.md
  - Results:
      - Experiments: experiments.md
      - Benchmarks: benchmarks.md
      - Reliability: reliability.md
      - Changelog: changelog.md
  # The API reference: one page per module group, each a mkdocstrings directive in docs/api/.
  - API reference:
      - api/index.md
      - rlfoundations.mdp: api/mdp.md
      - mdp.policies: api/mdp-policies.md
      - mdp.gradient: api/mdp-gradient.md
      - mdp.examples: api/mdp-examples.md
      - rlfoundations.td: api/td.md
      - Networks, rollout, advantages: api/sampled.md
      - Algorithms: api/algos.md
      - Trainer, settings, runs: api/trainer.md
      - Experiments: api/experiments.md
      - Plots: api/plots.md
