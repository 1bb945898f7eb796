"""Which loss term trains which parameters: the gradient norm each ``loss_*`` term of a loss
output sends into a group of parameters (e.g. a model's shared perception,
:meth:`~dell_rl.modules.BaselineModel.backbone_parameters`).

A term can be large and still teach a module nothing (its gradient there is zero), or small and
train it hard (an L1 on a residual of a few centimetres has a gradient of constant size): the
norms, not the loss values, say what shapes a shared part. ``tools/loss_gradients.py`` prints
them over the first steps of training a config's model on an ability.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.objectives.gradients import term_gradient_norms
    >>> w = torch.nn.Parameter(torch.tensor([3.0, 4.0]))
    >>> losses = TensorDict({"loss_a": (w * 1.0).sum(), "loss_b": torch.tensor(1.0, requires_grad=True),
    ...                      "ade": torch.tensor(0.5)}, [])
    >>> {k: round(v, 3) for k, v in term_gradient_norms(losses, [w]).items()}
    {'loss_a': 1.414, 'loss_b': 0.0}
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDictBase

__all__ = ["term_gradient_norms"]


def term_gradient_norms(losses: TensorDictBase, params: Iterable[torch.nn.Parameter]) -> dict[str, float]:
    """``{term: ‖∂term/∂params‖₂}`` for every ``loss_*`` entry of ``losses`` (0 for a term that
    does not reach ``params``). The graph is kept, so the caller can still ``backward()``."""
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("term_gradient_norms: no parameter requires a gradient")
    out = {}
    for key in losses.keys():
        if not (isinstance(key, str) and key.startswith("loss")):
            continue
        term = losses.get(key)
        if not term.requires_grad:
            out[key] = 0.0
            continue
        grads = torch.autograd.grad(term, params, retain_graph=True, allow_unused=True)
        out[key] = float(torch.sqrt(sum((g.float().square().sum() for g in grads if g is not None),
                                        torch.tensor(0.0))))
    return out
