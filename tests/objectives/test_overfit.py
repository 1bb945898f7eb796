"""Learning check: each model overfits 256 synthetic-but-structured frames on CPU.

Stated thresholds (waypoint ADE in metres on the 256 training frames, eval mode), to reach
within ``MAX_STEPS`` Adam steps of batch 16 on the ``tiny`` size (cosine learning rate
2e-3 → 1e-4). For scale: predicting the mean expert trajectory gives an ADE of about 7.6 m and
the untrained models about 13–15 m.

* baseline (L1 waypoints): ADE < 2.0 m;
* DeLL (anchor selection + offsets, eq. 7–9, 16 trajectory anchors taken from the frames'
  own expert trajectories, so that the check does not depend on the DPMM's clustering):
  ADE < 4.0 m. Top-1 routing among a few anchors is harder to fit than direct regression in
  this many steps: a wrongly routed frame costs metres.
"""

import pytest
import torch
from synthetic_frames import make_frames

from dell_rl.data import keys
from dell_rl.modules import ModelConfig, make_model
from dell_rl.objectives import BaselineLoss, DeLLLoss, total_loss

MAX_STEPS = 300
EVAL_EVERY = 25
THRESHOLD_M = {"baseline": 2.0, "dell": 4.0}


@pytest.fixture(scope="module")
def frames():
    return make_frames(256, seed=0)


@pytest.fixture(autouse=True)
def one_thread():
    """Small convolutions: one thread is as fast, and far more stable on a shared machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("arch", ["baseline", "dell"])
def test_overfits_256_frames(arch, frames):
    torch.manual_seed(0)
    model = make_model(ModelConfig.from_size("tiny", architecture=arch))
    if arch == "dell":
        model.trajectory_space.set_anchors(frames[keys.EXPERT_WAYPOINTS][::16])
        loss = DeLLLoss(model)
    else:
        loss = BaselineLoss(model)
    opt = torch.optim.Adam(loss.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, MAX_STEPS, eta_min=1e-4)
    g = torch.Generator().manual_seed(0)
    history = []
    for step in range(1, MAX_STEPS + 1):
        batch = frames[torch.randint(0, frames.shape[0], (16,), generator=g)]
        out = loss(batch)
        opt.zero_grad()
        total_loss(out).backward()
        opt.step()
        sched.step()
        if step % EVAL_EVERY == 0:
            model.eval()
            with torch.no_grad():
                ade = float(loss(frames)["ade"])
            model.train()
            history.append((step, round(ade, 2)))
            if ade < THRESHOLD_M[arch]:
                break
    print(arch, history)
    assert history[-1][1] < THRESHOLD_M[arch], f"{arch} ADE history {history}"
