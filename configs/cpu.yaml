# cpu: the config behind the single-task table (a learner that drives, on 2 CPU cores)
# model: dell_rl.modules.ModelConfig — 0.3M parameters: patchify stem, one fusion scale
model:
  architecture: dell
  dim: 64
  bev_channels: [24, 32, 64]
  bev_blocks: [1, 1, 1]
  bev_stem_stride: 4
  fusion_scales: 1
  object_layers: 1
  fusion_heads: 4
  decoder_layers: 2
  decoder_heads: 4
  ffn_ratio: 2
  aux_channels: 16
  speed_head: relative
  # three paths on fixed lane anchors (stay / left / right) and a score each (MultiPath)
  waypoint_modes: 3
  # ... that follow the route's centreline (obs/ego, contract 7), offsets read out from them
  route_frame: true
  # near-range stop-line / leader distances and the decelerations that stop there, into the ego
  # token (TSign seed 1, eval seed 1, 50 routes: SR 48 % without, 98 % with); and how hard the
  # side-lane followers' IDM would brake behind the ego (Merge seeds 1-3: 88 / 88 / 76 %, where
  # closing² / 2·gap gave 76 on seed 1)
  ego_kinematics: true
  ffem: true
  tfem: true
  evolutionary_decoder: true
  feature_anchors_max: 64
  trajectory_anchors_max: 64
  enhancement_heads: 4
  planner_layers: 2
  planner_heads: 4
  size: default

# data: 11 % of the paper's frames (EmgBrake 20.2K ... GiveWay 6.6K); aux raster 16x16
data:
  scale: 0.11
  min_frames: 5000
  workers: 2
  seed: 0
  env:
    observation:
      semantic_stride: 4
    # the expert stands 3 m short of stop-sign / traffic-light lines (1 m by default), inside
    # the 6 m zone where a stop counts: TSign run seeds 1-3, eval seed 1, 50 routes: 80 / 98 /
    # 100 % without, 96 / 100 / 96 with (stop-sign failures 8 / 0 / 0 -> 1 / 0 / 0). Only TSign
    # has such lines: the other abilities' labels are the same bit for bit
    expert:
      line_setback: 2.0

# train: plan losses only (aux_coef 0), 10 epochs
train:
  batch_size: 64
  epochs_aux: 0
  epochs: 10
  lr: 1.0e-3
  lr_min: 1.0e-5
  aux_coef: 0.0
  # braking frames not weighted since contract v7 (route frame): GiveWay seed 1 78 % without,
  # 64 % with x5; TSign seed 2 86 % without, as with it on v5 (where without gave 64)
  brake_weight: 0.0
  # start frames (standing ego, label moves it off) not weighted: with 4, Merge seed 1 fell from
  # 78 to 56 % and GiveWay from 42 to 36 % (README, "Contract v6"); Overtake's rows ran with 4
  start_weight: 0.0
  threads: 2
  log_every: 50
  refit:
    max_points: 1500

# four rounds of 10K learner-driven frames (expert-labelled) after epochs 2, 4, 6, 8; with 5K,
# run seeds 1-3, eval seed 1, 50 routes: TSign 92/86/76 -> 80/98/100, Merge 88/88/76 ->
# 86/94/82, GiveWay 78/72/68 -> 80/82/72. GiveWay (5K expert frames, the fewest) with 20K:
# baseline 94/96/92, DeLL 82/86/72 (14 below); with 30K: baseline 82/90/84, DeLL 86/86/84 (both
# 85.3), the one round size measured at which both models drive GiveWay (README, "Now: the cpu
# config as committed")
dagger:
  enabled: true
  rounds: 4
  frames: 10000
  ability_frames:
    GiveWay: 30000
  beta: 0.0
  workers: 2
  # the rounds drop the episodes still running when they have their frames (19-32 % of their env
  # steps, the learner's longest episodes), as every table of this config ran; keeping them, cut,
  # gave DeLL on GiveWay 80 / 80 / 54 % (seeds 1-3) against 82 / 86 / 72
  keep_unfinished: false

eval:
  routes_per_ability: 50
  seed: 0
  workers: 2

strategies:
  er:
    memory_frames: 2000
