# The Tool Flow baseline (ToolFlowNet-style; paper Tables I/II): the SurgFlow generator, unchanged, trained on the
# tools' motion instead of the object's: the K queries are the tools' jaw midpoints (observation.tool{i}.
# jaw_midpoint), the targets their displacement over H steps and their closure (flowkit/train/tool_flow.py).
#   flowkit train DATASET --config tool_flow_cpu --out runs/tool_flow
#   flowkit deploy --policy tool_flow --checkpoint runs/tool_flow --task needle_pickup --perception true
# Everything else is cpu_real's (its comments there):
name: tool_flow
model:
  horizon: 16
  width: 64
  depth: 2
  num_heads: 4
  mlp_ratio: 2.0
  sa_points: [128, 32]
  sa_radii: [0.01, 0.02]
  sa_samples: [16, 16]
  sa_mlp: [32, 64]
  query_knn: 3
  cloud_tokens: 128
  euler_steps: 10
  motion_scale_m: 0.001
data:
  targets: tool   # the tools' jaw midpoints are the queries (data.tools: resolved from the dataset)
  val_fraction: 0.2
  max_val_samples: 64
augment:
  rotation: z
  # Small angles only: the canonical object frame keeps the world's orientation (paper, "Problem Formulation"), so
  # which end of an object the tool grasps is visible in it; +-180 deg erases that cue (on the synthetic
  # set: contact F1 0.04 and grasp error no better than a random query, against 0.7 and ~1 mm at 20 deg).
  max_angle_deg: 20
  mask_patches: true
  num_patches: 32
  mask_ratio: 0.3
  mask_prob: 0.5
loss:
  occluded_flow_weight: 0.1
  magnitude_scale_m: 0.005
  magnitude_cap: 1.0
optim:
  lr: 1.0e-3
  warmup_steps: 50
  ema_decay: 0.995
steps: 800
batch_size: 16
eval_every: 200
checkpoint_every: 200
log_every: 25
eval_euler_steps: 10
eval_samples: 8
device: cpu
# One thread: these tensors are small, and on shared cores a second OpenMP thread made steps ~5x slower
# (0.55 s vs 2.5-3.5 s per step at load average 5.5, see docs/benchmarks.md).
num_threads: 1
