"""The study report's figures: PNG plots of grouped runs (:func:`~dell_rl.study.results.group_runs`).

SR-matrix heatmaps (one per group), per-stage DS / SR / multi-ability SR (paper Fig. 1),
knowledge-space sizes K_f / K_t, a t-SNE of the fused knowledge-space samples and the
trajectory anchors of DeLL-family runs. Each plot is drawn on its own Agg canvas (no pyplot, no
global backend change) and written atomically; the DeLL plots return ``(None, why)`` instead of
a path when a run lacks (or holds a broken) artifact.

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from dell_rl.study.plots import plot_sr_matrix
    >>> from dell_rl.study.results import group_runs
    >>> run = {"strategy": "finetune", "seed": 0, "abilities": ["Merge", "TSign"],
    ...        "sr_matrix": [[80.0, 20.0], [40.0, 60.0]], "stages": [{}, {}]}
    >>> (group,) = group_runs([run])
    >>> plot_sr_matrix(group, Path(tempfile.mkdtemp())).name
    'sr_matrix_finetune.png'
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dell_rl.data.atomic import atomic_write
from dell_rl.data.npz_io import read_npz
from dell_rl.data.storage import StorageError
from dell_rl.study.results import RunGroup
from dell_rl.study.statistics import mean_ci

__all__ = ["plot_anchors", "plot_knowledge_spaces", "plot_per_stage", "plot_sr_matrix", "plot_tsne"]

#: (stage key, plot title) of the per-stage panels
STAGE_PANELS = (("driving_score", "Driving score (%)"), ("success_rate", "Success rate (%)"),
                ("multi_ability_success_rate", "Multi-ability SR (%)"))


def _save(fig, path: Path) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temporary file in the folder, then rename)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write(path, lambda f: f.write(buf.getvalue()))
    return path


def _figure(width: float, height: float):
    """A matplotlib Figure on the Agg canvas (no pyplot, no global backend change)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def _slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_") or "run"


def plot_sr_matrix(group: RunGroup, plots: Path) -> Path:
    """``plots/sr_matrix_<label>.png``: the group's SR matrix (mean over seeds) as a heatmap."""
    sr = np.array([r["sr_matrix"] for r in group.runs], dtype=float).mean(axis=0)
    fig = _figure(1.3 * sr.shape[1] + 2.5, 0.7 * sr.shape[0] + 1.8)
    ax = fig.add_subplot()
    im = ax.imshow(sr, vmin=0.0, vmax=100.0, cmap="viridis", aspect="auto")
    for (i, j), v in np.ndenumerate(sr):
        ax.text(j, i, f"{v:.1f}", ha="center", va="center", color="white" if v < 60 else "black",
                fontsize=9)
    ax.set_xticks(range(sr.shape[1]), group.abilities)
    ax.set_yticks(range(sr.shape[0]), [group.stage_label(i).replace("After ", "")
                                       for i in range(sr.shape[0])])
    ax.set_xlabel("evaluated ability")
    ax.set_ylabel("after training on")
    ax.set_title(f"SR (%) {group.label}, mean over {len(group.runs)} seed(s)")
    fig.colorbar(im, ax=ax, label="SR (%)")
    return _save(fig, plots / f"sr_matrix_{_slug(group.label)}.png")


def plot_per_stage(groups: Sequence[RunGroup], plots: Path) -> Path | None:
    """``plots/per_stage.png``: DS, SR and multi-ability SR after each task, a line per group
    (joint as its upper-bound level); None without lifelong (non-joint) groups."""
    lifelong = [g for g in groups if not g.is_joint]
    if not lifelong:
        return None
    fig = _figure(15, 4.2)
    axes = fig.subplots(1, len(STAGE_PANELS))
    ref = lifelong[0]
    x = np.arange(1, len(ref.abilities) + 1)
    for ax, (key, title) in zip(axes, STAGE_PANELS, strict=True):
        for g in groups:
            v = g.stage_values(key)
            if g.is_joint:
                ax.axhline(np.nanmean(v), ls="--", color="grey", label=f"{g.label} (upper bound)")
                continue
            mean, gx = np.nanmean(v, axis=0), np.arange(1, v.shape[1] + 1)
            line, = ax.plot(gx, mean, marker="o", label=g.label)
            if v.shape[0] > 1:
                half = np.array([mean_ci(v[:, i])[1] for i in range(v.shape[1])])
                ax.fill_between(gx, mean - half, mean + half, color=line.get_color(), alpha=0.15)
        ax.set_xticks(x, [f"{i}\n{a}" for i, a in zip(x, ref.abilities, strict=True)])
        ax.set_xlabel("after task")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, plots / "per_stage.png")


def plot_knowledge_spaces(groups: Sequence[RunGroup], plots: Path) -> Path | None:
    """``plots/knowledge_spaces.png``: K_f and K_t after each task; None when no run recorded
    ``knowledge_spaces``."""
    ks = [g for g in groups if any(s.get("knowledge_spaces") for r in g.runs for s in r["stages"])]
    if not ks:
        return None
    fig = _figure(10, 4)
    axes = fig.subplots(1, 2)
    for ax, key in zip(axes, ("K_f", "K_t"), strict=True):
        for g in ks:
            v = g.stage_values("knowledge_spaces", key)
            x = np.arange(1, v.shape[1] + 1)
            ax.plot(x, np.nanmean(v, axis=0), marker="o", label=g.label)
            ax.set_xticks(x, [f"{i + 1}\n{s.get('after_task', '')}"
                              for i, s in enumerate(g.runs[0]["stages"])])
        ax.set_title(f"{key} (knowledge-space size) per stage")
        ax.set_xlabel("after task")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, plots / "knowledge_spaces.png")


def _artifact(group: RunGroup, key: str) -> tuple[dict | None, Path | None, str]:
    """The first seed of ``group`` whose artifact ``key`` exists: (run, path, why-not note)."""
    reasons = []
    for r in group.runs:
        name = (r.get("artifacts") or {}).get(key)
        if not name:
            continue
        if "run_dir" not in r:
            reasons.append(f"seed {r['seed']}: results given in memory, {name} cannot be located")
            continue
        path = Path(r["run_dir"]) / name
        if path.is_file():
            return r, path, ""
        reasons.append(f"seed {r['seed']}: {path} missing")
    return None, None, "; ".join(reasons) or f"no run recorded a {key} artifact"


def plot_tsne(group: RunGroup, plots: Path, max_points: int, perplexity: float,
              max_iter: int) -> tuple[Path | None, str]:
    """``plots/fks_tsne_<label>.png``: a t-SNE of the first seed's ``fks_samples`` artifact,
    coloured by ability, or ``(None, why)``."""
    run, path, why = _artifact(group, "fks_samples")
    if path is None:
        return None, why
    try:
        z = read_npz(path)  # numeric arrays only: a pickled one is refused, not run
    except StorageError as err:
        return None, str(err)
    if "features" not in z or "ability" not in z:
        return None, f"{path} lacks 'features' / 'ability' arrays"
    try:
        features, ability = np.asarray(z["features"], dtype=np.float32), np.asarray(z["ability"], dtype=np.int64)
    except (TypeError, ValueError) as err:
        return None, f"{path} holds non-numeric 'features' / 'ability' ({err})"
    if not np.isfinite(features).all():
        return None, f"{path} holds NaN or inf features"
    features = features.reshape(len(features), -1)
    if len(features) != len(ability):
        return None, f"{path}: {len(features)} features but {len(ability)} ability labels"
    if len(features) < 5:
        return None, f"{path}: only {len(features)} samples, too few for t-SNE"
    rng = np.random.default_rng(0)
    if len(features) > max_points:
        keep = np.sort(rng.choice(len(features), size=max_points, replace=False))
        features, ability = features[keep], ability[keep]
    from sklearn.manifold import TSNE

    p = float(min(perplexity, (len(features) - 1) / 3.0))
    xy = TSNE(n_components=2, perplexity=p, init="pca", learning_rate="auto", max_iter=max_iter,
              random_state=0).fit_transform(features)
    fig = _figure(6.5, 5.5)
    ax = fig.add_subplot()
    names = group.abilities
    for a in np.unique(ability):
        m = ability == a
        name = names[int(a)] if 0 <= int(a) < len(names) else "other"
        ax.scatter(xy[m, 0], xy[m, 1], s=6, alpha=0.7, label=name)
    ax.legend(fontsize=8, markerscale=2)
    ax.set_title(f"t-SNE of FKS samples: {group.label} seed {run['seed']} ({len(xy)} points)")
    ax.set_xticks([])
    ax.set_yticks([])
    return _save(fig, plots / f"fks_tsne_{_slug(group.label)}.png"), ""


def plot_anchors(group: RunGroup, plots: Path) -> tuple[Path | None, str]:
    """``plots/anchors_<label>.png``: the first seed's trajectory anchors after its last stage
    (``trajectory_anchors`` artifact) in the ego frame, or ``(None, why)``."""
    run, path, why = _artifact(group, "trajectory_anchors")
    if path is None:
        return None, why
    try:
        z = read_npz(path)
    except StorageError as err:
        return None, str(err)
    stages = sorted((int(k.split("_", 1)[1]), k) for k in z if re.fullmatch(r"stage_\d+", k))
    if not stages:
        return None, f"{path} holds no stage_<i> arrays"
    last, key = stages[-1]
    try:
        anchors = np.asarray(z[key], dtype=float)
    except (TypeError, ValueError) as err:
        return None, f"{path}: '{key}' is not numeric ({err})"
    if anchors.ndim != 3 or anchors.shape[-1] != 2:
        return None, f"{path}: {key} has shape {anchors.shape}, expected [K, T, 2]"
    if not np.isfinite(anchors).all():
        return None, f"{path}: {key} holds NaN or inf"
    fig = _figure(5, 6)
    ax = fig.add_subplot()
    for a in anchors:  # ego frame: x forward (up the page), y left (to the left)
        ax.plot(np.r_[0.0, a[:, 1]], np.r_[0.0, a[:, 0]], lw=1, alpha=0.8)
    ax.plot([0], [0], marker="^", color="black", ms=10, label="ego")
    ax.invert_xaxis()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("y (m, left ←)")
    ax.set_ylabel("x (m, forward)")
    ability = group.abilities[last] if 0 <= last < len(group.abilities) else "?"
    ax.set_title(f"{group.label} seed {run['seed']}: {len(anchors)} anchors after stage "
                 f"{last + 1} ({ability})", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, plots / f"anchors_{_slug(group.label)}.png"), ""
