# A small CPU preset: learns measurable contact flow on a synthetic or small dataset in minutes.
#   flowkit train DATASET --preset cpu_small
# Sizes: width 64, 2 DiT blocks, 128 cloud tokens per frame; batch 16, 1500 steps.
name: cpu_small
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
data:
  val_fraction: 0.2
  max_val_samples: 64
augment:
  rotation: z
  mask_patches: true
  num_patches: 32
  mask_ratio: 0.3
  mask_prob: 0.5
loss:
  occluded_flow_weight: 0.1
  magnitude_scale_m: 0.005
  magnitude_cap: 3.0
optim:
  lr: 1.0e-3
  warmup_steps: 50
  ema_decay: 0.995
steps: 1500
batch_size: 16
eval_every: 250
checkpoint_every: 250
log_every: 25
eval_euler_steps: 10
device: cpu
num_threads: 2
