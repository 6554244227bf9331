# The training data (retnav.data.config.DataConfig): the cache `retnav-collect stage=all` builds.
defaults:
  - data_schema
  - _self_
cache_dir: data/recordings/cache/open_sky
batch_size: 64
num_workers: 0          # batches come whole from the memory-mapped cache; workers rarely help
val_fraction: 0.25      # the paper's 75/25 split, by trajectory
split_seed: 0
holdout_eyes: []        # eye seeds held out entirely (generalisation to unseen eyes)
augment:
  brightness: 0.0
  contrast: 0.0
  noise_std: 0.0
  mirror: 0.0           # probability of reflecting a light-aligned sample across its light axis (docs/perception.md)
