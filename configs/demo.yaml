# demo: the cpu config's model, expert and training on a laptop budget (make demo).
# Single-task DeLL, run seed 1, eval seed 1, 50 routes, commit 9dcd3a1 (README, "make demo"):
# EmgBrake 90, TSign 80, Merge 86, Overtake 72, GiveWay 52 % (cpu config, DeLL means over 3 seeds: 96.7 / 99.3 / 87.3 / 92.0 / 80.0)
# The comments on settings it shares with configs/cpu.yaml quote the cpu config's measurements.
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

# data: 4 % of the paper's frames, at least 3000 a task (EmgBrake 7.4K ... GiveWay 3.3K); aux raster 16x16
data:
  scale: 0.04
  min_frames: 3000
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

# train: plan losses only (aux_coef 0), 6 epochs
train:
  batch_size: 64
  epochs_aux: 0
  epochs: 6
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

# two rounds of 4K learner-driven frames (expert-labelled) after epochs 2 and 4, 8K for GiveWay
# (the cpu config's four rounds of 10K / 20K are what its table needs; GiveWay seed 1 with 8K
# expert frames and two rounds of 12K: 54 %, 627 s of training against 218 s on a shared machine,
# at 4d5f488). The rounds keep their unfinished episodes, cut (keep_unfinished): at 4d5f488, with
# rounds that dropped them, the single-task DeLL runs above gave 86 / 80 / 88 / 68 / 42 %, the
# baseline's 90 / 36 / 76 / 24 / 74 against 94 / 58 / 78 / 76 / 62 (README, "make demo")
dagger:
  enabled: true
  rounds: 2
  frames: 4000
  ability_frames:
    GiveWay: 8000
  beta: 0.0
  workers: 2
  keep_unfinished: true

# 5 routes per ability after every task: the demo's numbers are a picture, not a result
eval:
  routes_per_ability: 5
  seed: 0
  workers: 2

strategies:
  er:
    memory_frames: 2000
