# ResNet-18 on a goal-centred fovea: views of input_size px at shrink factors 1, 2 and 4
# (native resolution around the goal, coarser context around it), stacked as channels with
# the goal's position in the frame. Needs a cache prepared with prepare.input=fovea and the
# same input_size and factors.
defaults:
  - resnet18
  - _self_

fusion: fovea
input_size: 96
fovea_factors: [1, 2, 4]
frame_hw: [480, 640]
