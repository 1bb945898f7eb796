# tiny: tests and CI (trains in seconds on one CPU core)
# model: owned by dell_rl.modules.ModelConfig (load_model_config rejects unknown keys)
model:
  architecture: dell
  dim: 32
  bev_channels: [16, 24, 32]
  bev_blocks: [1, 1, 1]
  object_layers: 1
  fusion_heads: 2
  decoder_layers: 1
  decoder_heads: 2
  ffn_ratio: 2
  aux_channels: 16
  ffem: true
  tfem: true
  evolutionary_decoder: true
  feature_anchors_max: 16
  trajectory_anchors_max: 32
  enhancement_heads: 2
  planner_layers: 1
  planner_heads: 2
  temperature: 1.0
  smooth_l1_beta: 1.0
  top_k: 1
  dropout: 0.0
  dpmm_gamma0: 5.0
  dpmm_n_laps: 10
  dpmm_feature_projection_dim: 32
  size: tiny

# data: dell_rl.study.DataConfig — 150 frames per task (about one episode each)
data:
  scale: 0.0005
  min_frames: 150
  workers: 1
  seed: 0
  env:
    observation:
      bev_size: 32
      max_objects: 8

# train: dell_rl.trainers.TrainConfig
train:
  batch_size: 16
  epochs_aux: 1
  epochs: 2
  lr: 3.0e-4
  lr_min: 3.0e-5
  threads: 1
  log_every: 5
  refit:
    max_points: 500
  fks_samples_per_task: 50

# eval: dell_rl.study.EvalConfig — one route per ability after every task
eval:
  routes_per_ability: 1
  seed: 0
  workers: 1

# strategies: each strategy's own knobs (dell_rl.lifelong)
strategies:
  er:
    memory_frames: 100
