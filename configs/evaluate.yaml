# retnav-evaluate: an exported model on a cache, by distance group.
#   retnav-evaluate artifact=data/runs/train/artifact
#   retnav-evaluate artifact=A cache_dir=OTHER_CACHE output_dir=O   # a foreign cache: one test split
defaults:
  - evaluate_schema
  - override hydra/job_logging: retnav
  - override hydra/hydra_logging: none
  - _self_
artifact: data/runs/train/artifact
cache_dir: null           # null = the training cache recorded in the artifact
output_dir: null          # null = <artifact>/../eval
groups_mm: [0.0, 0.5, 1.0, 2.0, 4.0]   # edges; the last group is 4+ mm
max_samples: 3000
last_mm: 2.0
slant_within_mm: 1.0        # slant.csv: Z error by approach slant within this distance
write_sidecar: null       # sidecar's sigma^2 table: null = only on the training cache
backend: auto
seed: 0
progress: true
hydra:
  output_subdir: null
  run:
    dir: .
