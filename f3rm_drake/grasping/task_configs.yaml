# Query-point distributions per task, in the gripper frame G (metres):
# origin midway between the fingertip pads, z = approach (out of the palm),
# y = finger opening axis. N_q points are drawn from N(mean, diag(std^2))
# with the given seed (paper Sec. 3.2; public tasks use std ~0.009-0.014 m).
# Tasks not listed here use `default`.
default:
  num_points: 100
  mean: [0.0, 0.0, 0.0]
  std: [0.012, 0.012, 0.012]
  seed: 0
mug_lip:          # across the rim: the wall between the fingers, the inside below
  num_points: 100
  mean: [0.0, 0.0, 0.005]
  std: [0.010, 0.014, 0.012]
  seed: 0
mug_handle:       # the handle between the fingers, the mug body beyond it as context
  num_points: 100
  mean: [0.0, 0.0, 0.008]
  std: [0.012, 0.013, 0.014]
  seed: 0
caterpillar_ear:
  num_points: 100
  mean: [0.0, 0.0, 0.004]
  std: [0.010, 0.012, 0.010]
  seed: 0
screwdriver_handle:
  num_points: 100
  mean: [0.0, 0.0, 0.0]
  std: [0.009, 0.012, 0.014]
  seed: 0
cup_grasp:
  num_points: 100
  mean: [0.0, 0.0, 0.005]
  std: [0.010, 0.014, 0.012]
  seed: 0
cup_on_rack:      # place: the peg tip ahead of the held cup along the approach axis
  num_points: 100
  mean: [0.0, 0.0, 0.03]
  std: [0.012, 0.012, 0.014]
  seed: 0
