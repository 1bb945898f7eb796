"""memoVB Dirichlet-process mixture of diagonal Gaussians (torch), with lifelong memory.

>>> import torch
>>> from dell_rl.dpmm import DPMM
>>> x = torch.cat([torch.randn(200, 3) - 5, torch.randn(200, 3) + 5])
>>> DPMM(dim=3).fit(x).n_components
2
"""

from dell_rl.dpmm.mixture import DPMM, Components
from dell_rl.dpmm.moves import Move
from dell_rl.dpmm.prior import NormalGammaPrior
from dell_rl.dpmm.standardize import FeatureMap
from dell_rl.dpmm.stats import Stats

__all__ = ["DPMM", "Components", "FeatureMap", "Move", "NormalGammaPrior", "Stats"]
