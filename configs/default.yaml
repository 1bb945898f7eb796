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
  top_k: 1
  dropout: 0.0
  dpmm_gamma0: 5.0
  dpmm_n_laps: 10
  dpmm_feature_projection_dim: 32
  size: default
