# The companion site (make docs): tools/build_site.py stages the repository's pages into
# build/site-src, where they link to one another as in the repository, and runs this.
site_name: aocompanion
site_description: Companion to Swanson et al. (MNRAS 2021), closed-loop predictive AO control with CNNs
docs_dir: build/site-src
site_dir: build/site
use_directory_urls: false  # pages as NAME.html: the site opens from the file system too
theme:
  name: material
  font: false  # no Google Fonts: the site makes no request outside itself
  features:
    - navigation.sections
plugins:
  - search
  - mkdocs-jupyter:
      execute: false  # the notebooks render as committed, their outputs included
      include: ["*.ipynb"]  # not the .py sources (mkdocs-jupyter's default takes them as notebooks)
      include_source: true
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex
exclude_docs: |  # the unexecuted notebook sources (their executed runs are under results/), the tests
  /notebooks/
  /tests/
  /.ci/
not_in_nav: |
  /*
  /**/*
nav:
  - Home: README.md
  - Tutorials:
      - Build a loop, compare the integrator with a shipped network: docs/tutorials/01_loop_integrator_vs_network.ipynb
      - Generate a campaign and train a predictor: docs/tutorials/02_campaign_and_training.ipynb
  - Guide:
      - User guide: docs/usage.md
      - Design: docs/design.md
      - The simulator: docs/simulator.md
      - Training to convergence: docs/training.md
  - Results:
      - Results: docs/results.md
      - Figures (medium): figures.md
      - Claims (medium): results/medium/claims.md
      - Headline points (medium): results/medium/headline_points.md
      - Summary (medium): results/medium/summary.md
      - Model cards (medium): weights/medium/MODEL_CARD.md
  - Notebooks (medium, executed):
      - 00 System: results/medium/notebooks/00_system.ipynb
      - 01 Campaign: results/medium/notebooks/01_campaign.ipynb
      - 02 Training: results/medium/notebooks/02_training.ipynb
      - 10 Prior effect: results/medium/notebooks/10_prior_effect.ipynb
      - 11 Strehl vs magnitude: results/medium/notebooks/11_strehl_vs_magnitude.ipynb
      - 12 Single runs: results/medium/notebooks/12_single_runs.ipynb
      - 13 Wind speed: results/medium/notebooks/13_wind_speed.ipynb
      - 14 r0: results/medium/notebooks/14_r0.ipynb
      - 15 Changing wind: results/medium/notebooks/15_changing_wind.ipynb
      - 16 More layers: results/medium/notebooks/16_more_layers.ipynb
      - 17 Outer scale: results/medium/notebooks/17_outer_scale.ipynb
      - 18 PSD: results/medium/notebooks/18_psd.ipynb
      - 19 Error budget: results/medium/notebooks/19_error_budget.ipynb
      - 20 Closed-loop training: results/medium/notebooks/20_closed_loop_training.ipynb
      - 90 Claims: results/medium/notebooks/90_claims.ipynb
  - Changelog: CHANGELOG.md
