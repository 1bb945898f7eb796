# default: the main job on a CPU laptop
# model: owned by dell_rl.modules.ModelConfig (load_model_config rejects unknown keys)
model:
  architecture: dell
  dim: 128
  bev_channels: [32, 64, 128]
  bev_blocks: [1, 1, 2]
  object_layers: 1
  fusion_heads: 4
  decoder_layers: 3
  decoder_heads: 4
  ffn_ratio: 2
  aux_channels: 32
  ffem: true
  tfem: true
  evolutionary_decoder: true
  feature_anchors_max: 64
  trajectory_anchors_max: 64
  enhancement_heads: 4
  planner_layers: 2
  planner_heads: 4
  temperature: 1.0
  smooth_l1_beta: 1.0
  top_k: 1
  dropout: 0.0
  dpmm_gamma0: 5.0
  dpmm_n_laps: 10
  dpmm_feature_projection_dim: 32
  size: default

# data: dell_rl.study.DataConfig — 1% of the paper's frames, at least 600 per task
# (EmgBrake 1840, TSign 1460, Merge 920, Overtake 780, GiveWay 600)
data:
  scale: 0.01
  min_frames: 600
  workers: 2
  seed: 0

# train: dell_rl.trainers.TrainConfig (paper §4.2 protocol, epochs scaled to a CPU)
train:
  batch_size: 32
  epochs_aux: 1
  epochs: 3
  lr: 3.0e-4
  lr_min: 3.0e-5
  threads: 2
  log_every: 20
  refit:
    max_points: 1500

# eval: dell_rl.study.EvalConfig — fixed before any training; never tuned
eval:
  routes_per_ability: 5
  seed: 0
  workers: 2

# strategies: each strategy's own knobs (dell_rl.lifelong)
strategies:
  er:
    memory_frames: 1000
