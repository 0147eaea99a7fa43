# The DP3 baseline (Ze et al. 2024, flowkit/model/dp3.py) on CPU: a point-cloud diffusion policy over action chunks,
# trained on the recorded kinematics (observation.state, action) of a `flowkit sim dataset`:
#   flowkit train DS --config dp3_cpu --out runs/dp3
#   flowkit deploy --policy dp3 --checkpoint runs/dp3 --task needle_pickup --perception true --num-points N
family: dp3
name: dp3
model:
  horizon: 16          # H_a actions per chunk (one per recorded frame)
  n_act: 4             # executed before replanning
  encoder_dims: [64, 128, 256]
  feature_dim: 64
  num_points: 256      # M rows of P_t by farthest point sampling (train and deploy)
  cloud_scale_m: 0.05
  hidden: 256
  depth: 3
  step_embed_dim: 64
  train_timesteps: 100
  inference_steps: 10  # DDIM
  clip_sample: true
steps: 3000
batch_size: 64
lr: 1.0e-3
weight_decay: 1.0e-6
seed: 0
min_cloud_points: 8
device: cpu
num_threads: 1
log_every: 100
