# cpu_real trained 5000 steps (docs/benchmarks.md, "Model policy, session 5"): the same model, data, augmentation,
# loss and optimiser as cpu_real.yaml; only steps, eval_every and checkpoint_every differ.
#   flowkit train DATASET --config cpu_real_long --out runs/NAME
name: cpu_real_long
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
steps: 5000
batch_size: 16
eval_every: 1000
checkpoint_every: 500
log_every: 25
eval_euler_steps: 10
eval_samples: 8
device: cpu
# One thread: these tensors are small, and on shared cores a second OpenMP thread made steps ~5x slower
# (0.55 s vs 2.5-3.5 s per step at load average 5.5, see docs/benchmarks.md).
num_threads: 1
