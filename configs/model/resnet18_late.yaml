# ResNet-18 with late goal fusion: image features computed once per frame, so the ~200 goal
# samples of the geometry step cost one backbone pass.
defaults:
  - resnet18
  - _self_

fusion: late
