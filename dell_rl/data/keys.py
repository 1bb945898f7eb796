"""The TensorDict key contract: every producer and consumer uses these names and shapes.

Change a name or a shape here and only here, and bump :data:`CONTRACT_VERSION` so that
storages written under the old contract are refused with a clear error.

Shapes are per frame; storages add ``[T]``, batches ``[B]``. The observation sizes depend on
the :class:`ObservationSpec` (``bev_size``, ``max_objects``); the defaults below are the ones
every config uses unless it says otherwise.

Example:
    >>> from dell_rl.data import keys
    >>> keys.OBS_BEV
    ('obs', 'bev')
    >>> keys.ABILITIES[keys.task_id("Merge")]
    'Merge'
    >>> float(keys.TARGET_SPEED_CLASSES[keys.speed_to_class(7.9)])
    9.0
    >>> keys.speed_two_hot(7.5)[2:4].tolist()  # 7.5 m/s: halfway between the 6 and 9 m/s bins
    [0.5, 0.5]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: 2: obs/bev and aux/bev_semantic are uint8; 3: expert/target_speed in m/s (float), agents
#: perceived within object_range; 4: the waypoints spaced along the path (WAYPOINT_SPACING);
#: 5: obs/ego holds the gaps and speeds of the leader and follower in the ego's and the
#: neighbouring lanes (NEIGHBOUR_FEATURES); 6: obs/ego holds the distance to the next give-way
#: line and the arrival time of the first priority vehicle at its conflicts (YIELD_FEATURES);
#: 7: obs/ego holds the ego route's centreline ahead (ROUTE_FEATURES)
CONTRACT_VERSION = 7

# --- abilities (tasks), in the lifelong order of the paper (§4.1) ----------------------------
ABILITIES: tuple[str, ...] = ("EmgBrake", "TSign", "Merge", "Overtake", "GiveWay")


def task_id(ability: str) -> int:
    """Index of ``ability`` in :data:`ABILITIES` (the value stored under ``"task"``)."""
    try:
        return ABILITIES.index(ability)
    except ValueError:
        raise ValueError(
            f"unknown ability {ability!r}; choose one of {', '.join(ABILITIES)}"
        ) from None


# --- observation keys ------------------------------------------------------------------------
OBS_BEV = ("obs", "bev")
OBS_OBJECTS = ("obs", "objects")
OBS_EGO = ("obs", "ego")

EXPERT_WAYPOINTS = ("expert", "waypoints")
EXPERT_TARGET_SPEED = ("expert", "target_speed")
EXPERT_ACTION = ("expert", "action")

AUX_BEV_SEMANTIC = ("aux", "bev_semantic")
AUX_BOXES = ("aux", "boxes")
AUX_BOXES_MASK = ("aux", "boxes_mask")

TASK = "task"
EPISODE = "episode"
STEP = "step"
SOURCE = "source"  # 0 = expert drove, 1 = learner drove (DAgger)
ROUND = "round"  # collection round of a task storage (0 = the first expert collection)
OUTCOME = "outcome"  # collection only, not stored: -1 while driving, 1 / 0 = the episode ended in success / not

MODEL_FUSED = ("model", "fused")
MODEL_WAYPOINTS = ("model", "waypoints")
MODEL_TARGET_SPEED_LOGITS = ("model", "target_speed_logits")
MODEL_TARGET_SPEED = ("model", "target_speed")  # float m/s, probability-weighted over the classes
MODEL_ANCHOR_LOGITS = ("model", "anchor_logits")
MODEL_ANCHOR_OFFSETS = ("model", "anchor_offsets")

ACTION = "action"
#: physical bounds of ``action`` (and ``expert/action``): acceleration (m/s²), front-wheel steering (rad)
ACCELERATION_RANGE = (-8.0, 4.0)
STEERING_RANGE = (-0.7, 0.7)

# --- BEV raster ------------------------------------------------------------------------------
#: ``obs/bev`` is uint8: a channel value ``x`` in [0, 1] is stored as ``round(BEV_SCALE * x)``
#: (a quarter of float32's bytes on disk and in every copy; consumers divide by ``BEV_SCALE``)
BEV_SCALE = 255


def encode_bev(bev: np.ndarray) -> np.ndarray:
    """uint8 ``obs/bev`` of a float raster with values in [0, 1].

    Example:
        >>> encode_bev(np.array([0.0, 0.5, 1.0])).tolist()
        [0, 128, 255]
    """
    bev = np.asarray(bev)
    if bev.dtype == np.uint8:
        return bev
    if bev.dtype.kind != "f":
        raise ValueError(f"obs/bev must be uint8 or a float raster in [0, 1], got dtype {bev.dtype}")
    if bev.size and (float(bev.min()) < 0.0 or float(bev.max()) > 1.0):
        raise ValueError(f"a float obs/bev must lie in [0, 1] (got [{bev.min():g}, {bev.max():g}]); "
                         f"scale it first (uint8 value = round({BEV_SCALE} * x))")
    return np.rint(bev * BEV_SCALE).astype(np.uint8)


#: channel order of ``obs/bev`` (values in [0, 1], stored as uint8 — :data:`BEV_SCALE`)
BEV_CHANNELS: tuple[str, ...] = (
    "drivable",  # any lane surface
    "lane_lines",  # lane borders (solid and dashed)
    "route",  # lanes of the ego route
    "vehicles",  # other agents' footprints
    "vehicle_speed",  # their speed / 30 m/s, on their footprint
    "stop",  # active stop zones: red/yellow light, unserved stop sign
    "speed_limit",  # the lane's speed limit / 30 m/s, on the drivable area
)

#: classes of ``aux/bev_semantic`` (later classes overwrite earlier ones)
BEV_SEMANTIC_CLASSES: tuple[str, ...] = (
    "background",
    "road",
    "route",
    "lane_line",
    "stop",
    "vehicle",
)

# --- object list -----------------------------------------------------------------------------
#: feature order of ``obs/objects`` rows, ego frame (x forward, y left), SI units
OBJECT_FEATURES: tuple[str, ...] = (
    "present",
    "x",
    "y",
    "cos_yaw",
    "sin_yaw",
    "vx",
    "vy",
    "length",
    "width",
    "static",
)

#: feature order of ``aux/boxes`` rows, ego frame
BOX_FEATURES: tuple[str, ...] = ("x", "y", "length", "width", "yaw", "speed", "static")

# --- expert plan -----------------------------------------------------------------------------
NUM_WAYPOINTS = 10
#: metres of arc length between consecutive waypoints along the planned path (20 m ahead).
#: Since contract v4 the waypoints are the *path* (TransFuser++'s path checkpoints) and the
#: target speed alone says how fast to drive it: points spaced in time collapse onto the ego at
#: a standstill and leave a learner no direction to start off in, nor a steady one while it
#: creeps.
WAYPOINT_SPACING = 2.0

# --- ego features ----------------------------------------------------------------------------
#: feature order of ``obs/ego``
EGO_FEATURES: tuple[str, ...] = (
    "speed",  # m/s
    "target_x",  # route target point, ego frame, m
    "target_y",
    "speed_limit",  # m/s, current lane
    "next_speed_limit",  # m/s, next change ahead on the route (= current if none)
    "dist_next_speed_limit",  # m to that change, clipped to 100
    "stop_dist",  # m to the next active-or-pending stop line on the route, clipped to 100
    "stop_sign",  # 1 if that stop line is a stop sign not yet served
    "light_red",  # state of the light at that stop line (all 0 if no light)
    "light_yellow",
    "light_green",
    "must_yield",  # 1 if the route crosses priority traffic ahead (give-way junction)
    # contract 6: a give-way line is a stop line whose "light" is the priority traffic
    "yield_dist",  # m to the next give-way line on the route, clipped to 100 (100: none)
    "yield_eta",  # s until the first perceived priority vehicle reaches a conflict the ego has
    # not yet cleared (0: one is in it), clipped to YIELD_ETA_CLIP (the clip: none coming)
    "yield_clear",  # s until that vehicle's rear leaves the conflict, clipped the same way
    "yield_next_eta",  # s until the second such vehicle arrives (the gap behind the first)
    # the perceived agents by lane (NEIGHBOUR_FEATURES): gaps bumper to bumper in m along the
    # lane, clipped to 100 (100 and speed 0: nobody there); speeds in m/s along the lane
    # (negative: oncoming); a side with no drivable lane has lane 0 and every gap 0
    "lead_gap",  # ego lane, the nearest agent ahead
    "lead_speed",
    "left_lane",  # 1 if a lane the ego may drive lies to its left
    "left_lead_gap",
    "left_lead_speed",
    "left_rear_gap",  # the nearest agent behind the ego in that lane
    "left_rear_speed",
    "right_lane",
    "right_lead_gap",
    "right_lead_speed",
    "right_rear_gap",
    "right_rear_speed",
    # contract 7: the route's centreline at ROUTE_ARCS m of arc ahead of the ego's projection
    # onto it (route_x_0, route_y_0: that projection), ego frame, m
    *(f"route_{axis}_{arc:g}" for arc in (WAYPOINT_SPACING * np.arange(NUM_WAYPOINTS + 1)) for axis in "xy"),
)
#: the entries of ``obs/ego`` for give-way junctions (contract 6): ``must_yield`` alone told a
#: learner neither how far the line is nor whether anyone comes, and a traced GiveWay route
#: reached the line at 4.5 m/s where the expert asked 0.5
YIELD_FEATURES: tuple[str, ...] = ("yield_dist", "yield_eta", "yield_clear", "yield_next_eta")
#: seconds at which the times of :data:`YIELD_FEATURES` are clipped: nobody arriving sooner
YIELD_ETA_CLIP = 10.0
#: the entries of ``obs/ego`` that describe the traffic by lane (contract 5): a lane change
#: hinges on the gap behind in the target lane, which the distance-sorted object list holds
#: only implicitly (an MLP on it predicted the expert's lane change of a blocked ego with AUC
#: 0.56; boosted trees on these gaps with 0.94)
NEIGHBOUR_FEATURES: tuple[str, ...] = EGO_FEATURES[EGO_FEATURES.index("lead_gap"):EGO_FEATURES.index("right_rear_speed") + 1]
#: arc lengths (m) ahead of the ego's projection onto its route at which ``obs/ego`` gives the
#: route's centreline (contract 7): 0 and the waypoints' arcs. The expert's path is its lane at
#: the waypoints' arcs with the ego's lateral offset decaying; on a one-lane route that lane is
#: the route, so a head that plans relative to it (``model.route_frame``) need only learn the
#: offset, and a 90-degree turn at a junction is no longer a 15 m regression from straight ahead
ROUTE_ARCS = WAYPOINT_SPACING * np.arange(NUM_WAYPOINTS + 1)
#: the ``obs/ego`` entries of the route's centreline, ``x`` and ``y`` alternating by arc
ROUTE_FEATURES: tuple[str, ...] = EGO_FEATURES[EGO_FEATURES.index("route_x_0"):]

#: bins (m/s) of the speed head's logits. The label ``expert/target_speed`` is the expert's
#: continuous target in m/s (since contract v3); a model predicts a distribution over these bins
#: and drives the probability-weighted speed, trained on the two-hot encoding of the label
#: (:func:`speed_two_hot`, as TransFuser++ does), whose weighted speed is the label itself.
TARGET_SPEED_CLASSES = np.array(
    [0.0, 3.0, 6.0, 9.0, 12.0, 15.0, 18.0, 21.0, 25.0, 30.0], dtype=np.float32
)
NUM_SPEED_CLASSES = len(TARGET_SPEED_CLASSES)


#: bins (m/s) of a *relative* speed head (``model.speed_head: relative``): the target speed
#: minus the ego speed, i.e. half the expert's acceleration (the controller's gain is 2 /s);
#: from -4 (−8 m/s², full braking) to +2 (+4 m/s²), finest near 0 where most driving is
SPEED_CHANGE_BINS = np.array(
    [-4.0, -3.0, -2.0, -1.5, -1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 2.0], dtype=np.float32
)


def speed_to_class(speed: float) -> int:
    """Nearest bin of :data:`TARGET_SPEED_CLASSES` to ``speed`` (m/s)."""
    return int(np.abs(TARGET_SPEED_CLASSES - float(speed)).argmin())


def speed_two_hot(speed) -> np.ndarray:
    """Two-hot weights ``[..., S]`` over :data:`TARGET_SPEED_CLASSES` of speeds in m/s.

    The two bins around each speed share its mass linearly, so ``weights @ TARGET_SPEED_CLASSES``
    is the speed itself (clipped to the bins' range).

    Example:
        >>> w = speed_two_hot([0.0, 10.0, 40.0])
        >>> (w @ TARGET_SPEED_CLASSES).tolist()
        [0.0, 10.0, 30.0]
    """
    bins = TARGET_SPEED_CLASSES.astype(np.float64)
    v = np.clip(np.asarray(speed, dtype=np.float64), bins[0], bins[-1])
    hi = np.clip(np.searchsorted(bins, v, side="right"), 1, len(bins) - 1)
    lo = hi - 1
    frac = (v - bins[lo]) / (bins[hi] - bins[lo])
    out = np.zeros(v.shape + (len(bins),), dtype=np.float32)
    np.put_along_axis(out, lo[..., None], (1.0 - frac)[..., None], axis=-1)
    np.put_along_axis(out, hi[..., None], frac[..., None], axis=-1)
    return out


@dataclass(frozen=True)
class ObservationSpec:
    """Sizes of the observation (the same for every ability of one config).

    The BEV covers ``[-behind, bev_size*resolution - behind)`` metres ahead of the ego and
    ``±bev_size*resolution/2`` to the sides; ``aux/bev_semantic`` is the same area at
    ``1/semantic_stride`` the resolution.
    """

    bev_size: int = 64
    bev_resolution: float = 1.0  # metres per pixel
    bev_behind: float = 16.0  # metres of the raster behind the ego
    semantic_stride: int = 2
    max_objects: int = 16
    #: metres (centre to centre) within which agents are perceived: the ``max_objects`` nearest
    #: of them fill ``obs/objects``, and the expert plans with the same agents only
    object_range: float = 100.0

    def shapes(self) -> dict[tuple[str, ...] | str, tuple[int, ...]]:
        """Per-frame shape of every observation, label and aux key."""
        s = self.bev_size
        h = s // self.semantic_stride
        return {
            OBS_BEV: (len(BEV_CHANNELS), s, s),
            OBS_OBJECTS: (self.max_objects, len(OBJECT_FEATURES)),
            OBS_EGO: (len(EGO_FEATURES),),
            EXPERT_WAYPOINTS: (NUM_WAYPOINTS, 2),
            EXPERT_TARGET_SPEED: (),
            EXPERT_ACTION: (2,),
            AUX_BEV_SEMANTIC: (h, h),
            AUX_BOXES: (self.max_objects, len(BOX_FEATURES)),
            AUX_BOXES_MASK: (self.max_objects,),
        }

    def dtypes(self) -> dict[tuple[str, ...] | str, np.dtype]:
        """numpy dtype of every key in :meth:`shapes`."""
        out = {k: np.dtype(np.float32) for k in self.shapes()}
        out[OBS_BEV] = np.dtype(np.uint8)
        out[AUX_BEV_SEMANTIC] = np.dtype(np.uint8)
        out[AUX_BOXES_MASK] = np.dtype(bool)
        return out


def name_of(key: tuple[str, ...] | str) -> str:
    """The ``/``-joined name of a (nested) key, as the file formats spell it.

    Example:
        >>> name_of(("expert", "target_speed")), name_of("task")
        ('expert/target_speed', 'task')
    """
    return "/".join(key) if isinstance(key, tuple) else key


#: numpy dtype of every stored key by its ``/``-joined name: the one table the converters read
STORED_DTYPES: dict[str, np.dtype] = {
    **{name_of(k): v for k, v in ObservationSpec().dtypes().items()},
    ACTION: np.dtype(np.float32),
    "next/reward": np.dtype(np.float32),
    "next/done": np.dtype(bool),
    "next/terminated": np.dtype(bool),
    "next/truncated": np.dtype(bool),
    TASK: np.dtype(np.int64),
    EPISODE: np.dtype(np.int64),
    STEP: np.dtype(np.int64),
    SOURCE: np.dtype(np.int64),
    ROUND: np.dtype(np.int64),
}


def check_target_speed(values: np.ndarray) -> None:
    """Refuse ``expert/target_speed`` values that are not speeds in m/s (contract v3).

    Raises:
        ValueError: integer values (v2 class indices), negative or non-finite speeds, with the
            fix; the caller adds where they came from.
    """
    a = np.asarray(values)
    if a.dtype.kind in "iub":
        raise ValueError(
            f"expert/target_speed is {a.dtype}; since key contract v3 it holds the "
            "expert's target speed in m/s (float32), not a class index. Store the continuous "
            "target, or collect the data again"
        )
    if a.size and (not np.all(np.isfinite(a)) or float(a.min()) < 0.0):
        raise ValueError("expert/target_speed must hold finite speeds >= 0 m/s")


#: fixed per-frame dimensions of the stored keys by name (None: set by the observation config)
FRAME_SHAPES: dict[str, tuple[int | None, ...]] = {
    "obs/bev": (len(BEV_CHANNELS), None, None), "obs/objects": (None, len(OBJECT_FEATURES)),
    "obs/ego": (len(EGO_FEATURES),), "expert/waypoints": (NUM_WAYPOINTS, 2), "expert/target_speed": (),
    "expert/action": (2,), "action": (2,), "aux/boxes": (None, len(BOX_FEATURES)), "aux/boxes_mask": (None,),
    "aux/bev_semantic": (None, None), SOURCE: (), ROUND: (), STEP: (), EPISODE: ()}


def shape_error(name: str, frame_shape: tuple[int, ...]) -> str | None:
    """Why ``frame_shape`` (one frame's, time axis removed) does not fit key ``name``, or None.

    Example:
        >>> shape_error("expert/waypoints", (10, 2)), shape_error("expert/waypoints", (9, 2))
        (None, 'expert/waypoints has per-frame shape [9, 2], the contract needs [10, 2]')
    """
    want = FRAME_SHAPES.get(name)
    have = tuple(frame_shape)
    if want is None or (len(have) == len(want) and all(w in (None, h) for w, h in zip(want, have, strict=True))):
        return None
    shown = ["*" if w is None else w for w in want]
    return f"{name} has per-frame shape {list(have)}, the contract needs {shown}"


def check_frames(name: str, values: np.ndarray) -> None:
    """Refuse an array of frames (time first) for key ``name`` that is not numeric, has another
    per-frame shape than the contract's (:data:`FRAME_SHAPES`) or holds NaN / inf.

    Raises:
        ValueError: naming the key (and the first step with a non-finite value); the caller
            adds where it came from.

    Example:
        >>> check_frames("obs/ego", np.zeros((2, len(EGO_FEATURES))))
        >>> check_frames("obs/ego", np.array([["a"] * 12]))
        Traceback (most recent call last):
        ...
        ValueError: obs/ego holds <U1 values; it must be numeric (stored as float32)
        >>> check_frames("obs/ego", np.array([[0.0] * len(EGO_FEATURES), [np.nan] * len(EGO_FEATURES)]))
        Traceback (most recent call last):
        ...
        ValueError: obs/ego holds NaN or inf (first at step 1); every float of a frame must be finite
    """
    a = np.asarray(values)
    if a.dtype.kind not in "biuf":
        stored = STORED_DTYPES.get(name)
        raise ValueError(f"{name} holds {a.dtype} values; it must be numeric"
                         + (f" (stored as {stored})" if stored is not None else ""))
    if a.ndim and (why := shape_error(name, a.shape[1:])):
        raise ValueError(why)
    if a.dtype.kind != "f" or not a.size or np.isfinite(a).all():
        return
    rows = np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1) if a.ndim else np.array([False])
    raise ValueError(f"{name} holds NaN or inf (first at step {int(np.argmin(rows))}); every float of "
                     "a frame must be finite")
