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
  top_k: 1
  dropout: 0.0
  dpmm_gamma0: 5.0
  dpmm_n_laps: 10
  dpmm_feature_projection_dim: 32
  size: tiny
