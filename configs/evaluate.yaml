# retnav-evaluate: an exported model on its training cache, by distance group.
#   retnav-evaluate artifact=data/runs/train/artifact
defaults:
  - evaluate_schema
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_
artifact: data/runs/train/artifact
cache_dir: null           # null = the cache recorded in the artifact
output_dir: null          # null = <artifact>/../eval
groups_mm: [0.0, 0.5, 1.0, 2.0, 4.0]   # edges; the last group is 4+ mm
max_samples: 3000
last_mm: 2.0
write_sidecar: true
backend: auto
seed: 0
progress: true
hydra:
  output_subdir: null
  run:
    dir: .
