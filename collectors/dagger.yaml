# collectors/dagger.py: DAgger rounds with a trained policy, appended to a copy of a task storage.
run: runs/default/finetune/seed_0   # a `dell lifelong` or `dell task` run directory (its checkpoint.pt)
ability: Merge
expert: data/default                # dataset directory holding <ability>/ (copied, never written)
out: data/dagger                    # where the aggregate storage goes (out/<ability>/)
rounds: 2
frames: 400                         # expert-labelled frames per round
beta: 0.5                           # probability that the expert drives in round 0
beta_decay: 0.5                     # beta of round r = beta * beta_decay**r
per: step                           # mix per "step" or per "episode"
workers: 1
seed: 0                             # seed of the beta-mixing draws (routes continue after the copied storage's)
steps_per_batch: 200
