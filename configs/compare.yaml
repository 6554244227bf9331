# retnav-compare: navigation runs side by side (retnav/nav/compare.py).
#   retnav-compare 'runs=[data/navigate/a,data/navigate/b]' 'labels=[paper,looks]'
#   retnav-compare 'runs=[data/navigate/table1]' output_dir=data/compare/table1  # protocol=all
defaults:
  - compare_schema
  - override hydra/job_logging: retnav
  - override hydra/hydra_logging: none
  - _self_
runs: []                  # retnav-navigate output folders (or folders of protocol folders)
labels: null              # one per run; null = the folders' names
output_dir: data/compare  # compare.png, compare.csv, compare.md
ceiling_mm: 0.6           # stops higher than this are drawn at it, as ^
title: null               # null = the predictors and eye seeds
hydra:
  output_subdir: null
  run:
    dir: .
