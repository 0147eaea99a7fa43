# The inverse dynamics model of SurgFlow+IDM (flowkit/model/idm.py) on CPU: (proprio state, contact flow over H) ->
# the next H_a actions as deltas from the state, trained on the recorded kinematics (observation.state, action) with
# the dataset's contact-flow labels as input; at deploy the paired generator's prediction replaces the labels:
#   flowkit train DS --config idm_cpu --generator runs/surgflow --out runs/idm
#   flowkit deploy --policy surgflow_idm --checkpoint runs/idm --task needle_pickup --perception true --num-points N
family: idm
name: idm
model:
  horizon: 16          # H_a actions per chunk (one per recorded frame)
  n_act: 4             # executed before replanning
  query_dims: [128, 128]
  hidden: 256
  depth: 2
  position_scale_m: 0.05
  flow_scale_m: 0.01
steps: 3000
batch_size: 64
lr: 1.0e-3
weight_decay: 1.0e-6
seed: 0
min_cloud_points: 8
device: cpu
num_threads: 1
log_every: 100
