# The paper's setting (N = 1024 points, K = 64 queries; Sec. "Contact Flow Generation"), for a GPU.
#   flowkit train DATASET --preset paper        (several GPUs: torchrun --nproc-per-node 4 ...)
# The paper keeps all N per-point features of both clouds as tokens: cloud_tokens: 0.
name: paper
model:
  horizon: 16
  width: 256
  depth: 8
  num_heads: 8
  mlp_ratio: 4.0
  sa_points: [512, 128]
  sa_radii: [0.005, 0.015]
  sa_samples: [32, 32]
  sa_mlp: [128, 256]
  query_knn: 3
  cloud_tokens: 0
  euler_steps: 10
data:
  val_fraction: 0.1
  max_val_samples: 512
augment:
  rotation: z
  mask_patches: true
  num_patches: 64
  mask_ratio: 0.3
  mask_prob: 0.5
loss:
  occluded_flow_weight: 0.1
  magnitude_scale_m: 0.005
  magnitude_cap: 3.0
optim:
  lr: 3.0e-4
  weight_decay: 0.01
  warmup_steps: 1000
  ema_decay: 0.999
steps: 100000
batch_size: 64
eval_every: 2000
checkpoint_every: 5000
log_every: 50
device: auto
