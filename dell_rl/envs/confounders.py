"""Apply sensor confounders (:class:`~dell_rl.envs.config.Confounders`) to an observation.

Example:
    >>> import numpy as np
    >>> from dell_rl.envs.config import Confounders
    >>> from dell_rl.envs.confounders import ConfounderSampler
    >>> sampler = ConfounderSampler(Confounders(bev_noise=0.1))
    >>> sampler.reset(np.random.default_rng(0))
    >>> obs = {("obs", "bev"): np.zeros((7, 4, 4), np.uint8)}
    >>> bool(sampler.apply(obs)[("obs", "bev")].max() > 0)
    True
"""

from __future__ import annotations

import numpy as np

from dell_rl.data import keys
from dell_rl.envs.config import Confounders

#: side (pixels) of the square the brake cue lights in the top-left corner of the BEV ``stop``
#: channel (one patch of the cpu model's 4x4 patchify stem)
BRAKE_CUE_PIXELS = 4
_STOP = keys.BEV_CHANNELS.index("stop")


class ConfounderSampler:
    """Per-episode random state of the confounders; perturbs only the ``obs`` keys.

    ``position_jitter`` moves the whole ego frame by one per-episode offset ``(dx, dy)`` (m):
    object positions gain it and the BEV content shifts the same way, by whole pixels of
    ``bev_resolution`` metres (rows and columns that enter the raster are empty). The brake cue
    is drawn last, over any noise: lit when ``expert/action`` is in the observation and brakes
    harder than ``brake_cue_threshold``, else on ``brake_cue_rate`` of the steps.
    """

    def __init__(self, config: Confounders, bev_resolution: float = 1.0):
        self.config = config
        self.bev_resolution = float(bev_resolution)
        self.rng = np.random.default_rng(0)
        self.offset = np.zeros(2)

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.offset = rng.normal(0.0, self.config.position_jitter, size=2) if self.config.position_jitter else np.zeros(2)

    def apply(self, obs: dict) -> dict:
        c = self.config
        if not c.active:
            return obs
        out = dict(obs)
        if keys.OBS_BEV in obs:
            bev = obs[keys.OBS_BEV]
            if c.position_jitter:
                # x forward is up (towards row 0), y left is towards column 0
                rows, cols = (-int(round(x / self.bev_resolution)) for x in self.offset)
                bev = _shift(bev, rows, cols)
            if c.bev_noise:
                noisy = bev / keys.BEV_SCALE + self.rng.normal(0.0, c.bev_noise, bev.shape)
                bev = keys.encode_bev(np.clip(noisy, 0.0, 1.0))
            out[keys.OBS_BEV] = bev
        if keys.OBS_OBJECTS in obs:
            objects = obs[keys.OBS_OBJECTS].copy()
            present = objects[:, 0] > 0
            xy = slice(1, 3)
            v = slice(5, 7)
            if c.position_jitter:
                objects[present, xy] += self.offset
            if c.object_noise:
                n = int(present.sum())
                objects[present, xy] += self.rng.normal(0.0, c.object_noise, (n, 2))
                objects[present, v] += self.rng.normal(0.0, c.object_noise, (n, 2))
            if c.object_dropout:
                drop = present & (self.rng.random(len(objects)) < c.object_dropout)
                objects[drop] = 0.0
            out[keys.OBS_OBJECTS] = objects.astype(np.float32)
        if c.brake_cue and keys.OBS_BEV in out:
            out[keys.OBS_BEV] = self._cue(out[keys.OBS_BEV], obs.get(keys.EXPERT_ACTION))
        return out

    def brake_cue_lit(self, expert_action: np.ndarray | None) -> bool:
        """Whether the brake cue is lit this step (draws from the episode's generator only
        without an expert action)."""
        c = self.config
        if expert_action is not None:
            return bool(float(expert_action[0]) < -c.brake_cue_threshold)
        return bool(self.rng.random() < c.brake_cue_rate)

    def _cue(self, bev: np.ndarray, expert_action: np.ndarray | None) -> np.ndarray:
        lit = self.brake_cue_lit(expert_action)
        bev = bev.copy()
        bev[_STOP, :BRAKE_CUE_PIXELS, :BRAKE_CUE_PIXELS] = keys.BEV_SCALE if lit else 0
        return bev


def _shift(a: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """``a[..., H, W]`` moved by ``rows`` down and ``cols`` right; vacated pixels are 0."""
    out = np.zeros_like(a)
    h, w = a.shape[-2:]
    if abs(rows) >= h or abs(cols) >= w:
        return out
    src_r, dst_r = slice(max(0, -rows), h - max(0, rows)), slice(max(0, rows), h - max(0, -rows))
    src_c, dst_c = slice(max(0, -cols), w - max(0, cols)), slice(max(0, cols), w - max(0, -cols))
    out[..., dst_r, dst_c] = a[..., src_r, src_c]
    return out
