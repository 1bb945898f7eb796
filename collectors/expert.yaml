# collectors/expert.py: expert rollouts on training routes into task storages (out/<ability>/).
out: data/highway          # dataset directory
abilities: [EmgBrake, TSign, Merge, Overtake, GiveWay]
scale: 0.05                # frames per task = max(min_frames, scale x the paper's 184K/146K/92K/78K/11K)
min_frames: 1
frames: null               # or a fixed number of frames for every listed ability
workers: 2                 # collector processes (1: in this process)
seed: 0                    # collection seed in [0, 64): the block of training routes
resume: true               # continue existing storages from their last complete episode
steps_per_batch: 200
envs_per_worker: null      # sub-envs per worker stepped in lockstep (null: up to 8, fewer for small tasks)
env: {}                    # env config of every ability (e.g. {observation: {bev_size: 32}})
