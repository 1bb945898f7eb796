# paper: the paper's widths (§3): D = 256, fused 11 x 256, 20-d trajectories; GPU scale
# model: owned by dell_rl.modules.ModelConfig (load_model_config rejects unknown keys)
model:
  architecture: dell
  dim: 256
  bev_channels: [64, 128, 256]
  bev_blocks: [2, 2, 2]
  object_layers: 2
  fusion_heads: 8
  decoder_layers: 6
  decoder_heads: 8
  ffn_ratio: 4
  aux_channels: 64
  ffem: true
  tfem: true
  evolutionary_decoder: true
  feature_anchors_max: 64
  trajectory_anchors_max: 64
  enhancement_heads: 8
  planner_layers: 2
  planner_heads: 8
  temperature: 1.0
  smooth_l1_beta: 1.0
  top_k: 1
  dropout: 0.0
  dpmm_gamma0: 5.0
  dpmm_n_laps: 10
  dpmm_feature_projection_dim: 32
  size: paper

# data: dell_rl.study.DataConfig — the paper's task sizes (184K / 146K / 92K / 78K / 11K frames)
data:
  scale: 1.0
  min_frames: 600
  workers: 8
  seed: 0

# train: dell_rl.trainers.TrainConfig — paper §4.2: 30 epochs per stage, 3e-4 → 3e-5
train:
  batch_size: 64
  epochs_aux: 30
  epochs: 30
  lr: 3.0e-4
  lr_min: 3.0e-5
  device: auto
  refit:
    max_points: 20000

# eval: dell_rl.study.EvalConfig
eval:
  routes_per_ability: 50
  seed: 0
  workers: 8
