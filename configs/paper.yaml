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
  top_k: 1
  dropout: 0.0
  dpmm_gamma0: 5.0
  dpmm_n_laps: 10
  dpmm_feature_projection_dim: 32
  size: paper
