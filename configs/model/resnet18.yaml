# The paper's goal-conditioned ResNet-18 (retnav.model.config.ModelConfig).
# Override from the command line, e.g. `model.input_size=224 model.fusion=late`.
defaults:
  - model_schema
  - _self_

arch: resnet18
input_size: 128            # px, square network input
fusion: early              # early = the paper's RGB+goal input; late = image features once per frame
mask: gaussian             # goal layer: gaussian (keeps sub-pixel position) | binary (the paper's disc)
mask_sigma_px: 1.0         # gaussian sigma / disc radius, resized px
mean: [0.485, 0.456, 0.406]
std: [0.229, 0.224, 0.225]
bin_lo_mm: [-8.54, -8.87, -7.0]
bin_width_mm: 0.02         # the paper's 0.02 mm bins ...
n_bins: [854, 887, 360]    # ... 854/887/360 along X/Y/Z
late_channels: 256
late_fourier: 4
decode: expectation        # expectation (softmax mean) | argmax (bin centre)
label_sigma_bins: 0.0      # 0 = one-hot cross-entropy (the paper); > 0 = Gaussian soft labels
lr: 0.001
weight_decay: 0.0001
schedule: cosine           # cosine | onecycle | constant
warmup_frac: 0.02
min_lr_frac: 0.01
last_mm: 2.0               # val/mae_last2mm_* over rows with |d| < 2 mm
channels_last: true        # NHWC convolutions: same numbers; with bf16 ~3x fp32 NCHW on CPU
