"""Task storage ⇄ MCAP: logs a user opens in Foxglove, and that rebuild the storage exactly.

:func:`export_mcap` writes one MCAP file per episode (or one per task) with these channels:

=================  ===========================  ===========  ==========================================
topic              schema                       encoding     content
=================  ===========================  ===========  ==========================================
``/dell/frame``    ``dell.Frame``               ``dell-npz`` the whole frame as ``.npz`` bytes (exact)
``/ego``           ``dell.EgoState``            ``json``     ego features by name, for plots
``/objects``       ``foxglove.SceneUpdate``     ``protobuf`` agent boxes as cubes in the ``ego`` frame
``/expert/plan``   ``foxglove.PosesInFrame``    ``protobuf`` the expert's 10 waypoints
``/model/plan``    ``foxglove.PosesInFrame``    ``protobuf`` the model's waypoints, when frames have them
=================  ===========================  ===========  ==========================================

The Foxglove channels carry the official message definitions (the ``foxglove-schemas-protobuf``
package): each schema record holds the protobuf ``FileDescriptorSet`` of its message, so any MCAP
reader decodes them without knowing Foxglove's names (``mcap_protobuf.decoder.DecoderFactory`` in
Python). ``/ego`` has a JSON Schema listing the :data:`~dell_rl.data.keys.EGO_FEATURES`. A cube is
centred on the box (``x``, ``y``, height 0.75 m), turned by its ``yaw`` about z, sized
``length × width × 1.5`` m and orange (green for ``static`` boxes); masked-out boxes are left out.

Log time is ``10 Hz × step`` from the episode's start (episodes follow each other in a task
file); message timestamps are the log times. The storage's ``meta.json`` travels as the MCAP
metadata record ``dell.meta``. :func:`import_mcap` reads ``/dell/frame`` (and ``dell.meta``) back
into a task storage, identical in keys, shapes, dtypes and values.

Example:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> from dell_rl.data.keys import EGO_FEATURES
    >>> from dell_rl.data.storage import TaskStorage
    >>> from dell_rl.data.mcap_io import export_mcap, import_mcap
    >>> tmp = tempfile.mkdtemp()
    >>> st = TaskStorage.create(tmp + "/Merge", "Merge", capacity=10)
    >>> st.append(TensorDict({"obs": {"ego": torch.rand(4, len(EGO_FEATURES))}, "expert": {"waypoints": torch.rand(4, 10, 2)},
    ...                       "episode": torch.full((4,), 3), "step": torch.arange(4)}, [4]), episodes=[(3, 99, 4)])
    >>> files = export_mcap(tmp + "/Merge", tmp + "/mcap")
    >>> back = import_mcap(tmp + "/mcap", tmp + "/again/Merge")
    >>> bool((back[:]["obs", "ego"] == st[:]["obs", "ego"]).all()), back.episode_ids
    (True, [3])

Any MCAP reader decodes the Foxglove channels from the schemas in the file:
    >>> from mcap.reader import make_reader
    >>> from mcap_protobuf.decoder import DecoderFactory
    >>> with open(files[0], "rb") as f:
    ...     reader = make_reader(f, decoder_factories=[DecoderFactory()])
    ...     plans = [m for *_, m in reader.iter_decoded_messages(topics=["/expert/plan"])]
    >>> len(plans), plans[1].DESCRIPTOR.full_name, len(plans[1].poses), plans[1].timestamp.ToNanoseconds()
    (4, 'foxglove.PosesInFrame', 10, 100000000)
"""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path

import numpy as np
import torch
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_protobuf.schema import register_schema
from tensordict import TensorDict

from dell_rl.data import keys
from dell_rl.data.atomic import atomic_write
from dell_rl.data.npz_io import read_npz
from dell_rl.data.storage import StorageError, TaskStorage, building, check_new_storage

FRAME_TOPIC = "/dell/frame"
META_NAME = "dell.meta"
_SEP = "/"
_STEP_NS = 100_000_000  # 10 Hz
_EGO_SCHEMA = {"title": "dell.EgoState", "description": "obs/ego by feature name (dell_rl.data.keys.EGO_FEATURES)",
               "type": "object", "properties": {name: {"type": "number"} for name in keys.EGO_FEATURES},
               "required": list(keys.EGO_FEATURES)}


def _schema_bytes(obj: dict) -> bytes:
    return json.dumps(obj).encode()


def _frame_bytes(row: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **row)
    return buf.getvalue()


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0)))


def _poses(waypoints: np.ndarray, t: int) -> bytes:
    """``foxglove.PosesInFrame`` of ``[N, 2]`` waypoints (ego frame)."""
    msg = PosesInFrame(frame_id="ego", poses=[_pose(float(x), float(y)) for x, y in waypoints])
    msg.timestamp.FromNanoseconds(t)
    return msg.SerializeToString()


def _scene(boxes: np.ndarray, mask: np.ndarray, t: int) -> bytes:
    """``foxglove.SceneUpdate``: one entity ``agents`` with a cube per unmasked ``aux/boxes`` row."""
    x, y, length, width, yaw, static = (keys.BOX_FEATURES.index(n) for n in ("x", "y", "length", "width", "yaw", "static"))
    cubes = [CubePrimitive(pose=_pose(float(b[x]), float(b[y]), 0.75, float(b[yaw])),
                           size=Vector3(x=float(b[length]), y=float(b[width]), z=1.5),
                           color=Color(r=0.9, g=0.6 if b[static] else 0.2, b=0.2, a=0.8))
             for b, m in zip(boxes, mask, strict=True) if m]
    entity = SceneEntity(frame_id="ego", id="agents", frame_locked=True, cubes=cubes)
    entity.timestamp.FromNanoseconds(t)
    return SceneUpdate(entities=[entity]).SerializeToString()


def export_mcap(storage_dir: str | os.PathLike, out_dir: str | os.PathLike, per: str = "episode") -> list[Path]:
    """Write a task storage as MCAP files (``per="episode"`` or ``"task"``) into ``out_dir``.

    Returns the written paths; each file is written to a temporary name and renamed.
    """
    if per not in ("episode", "task"):
        raise ValueError(f"per must be 'episode' or 'task', got {per!r}")
    st = TaskStorage.open(storage_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = st[:] if len(st) else None
    episodes = st.episode_spans()
    groups = [[e] for e in episodes] if per == "episode" else [episodes]
    meta = {k: json.dumps(v) for k, v in st.meta.items()}
    written = []
    for group in groups:
        name = f"{st.ability}_episode{group[0][0]:08d}.mcap" if per == "episode" else f"{st.ability}.mcap"
        path = out / name
        atomic_write(path, lambda f, group=group: _write_file(f, frames, group, meta))
        written.append(path)
    return written


def _write_file(f, frames, group, meta: dict) -> None:
    from mcap.writer import Writer

    w = Writer(f)
    w.start(profile="", library="dell-rl")
    key_names = [] if frames is None else sorted(frames.flatten_keys(_SEP).keys())
    frame_schema = w.register_schema("dell.Frame", SchemaEncoding.JSONSchema, _schema_bytes(
        {"title": "dell.Frame", "description": "npz of one frame; keys joined by '/'",
         "type": "object", "keys": key_names, "contract_version": keys.CONTRACT_VERSION}))
    scene_schema, poses_schema = register_schema(w, SceneUpdate), register_schema(w, PosesInFrame)
    channels = {
        FRAME_TOPIC: w.register_channel(FRAME_TOPIC, "dell-npz", frame_schema),
        "/ego": w.register_channel("/ego", MessageEncoding.JSON,
                                   w.register_schema("dell.EgoState", SchemaEncoding.JSONSchema, _schema_bytes(_EGO_SCHEMA))),
        "/objects": w.register_channel("/objects", MessageEncoding.Protobuf, scene_schema),
        "/expert/plan": w.register_channel("/expert/plan", MessageEncoding.Protobuf, poses_schema),
    }
    if frames is not None and keys.MODEL_WAYPOINTS in frames.keys(True):
        channels["/model/plan"] = w.register_channel("/model/plan", MessageEncoding.Protobuf, poses_schema)
    w.add_metadata(META_NAME, meta)
    t0 = 0
    for _, start, end in group:
        _write_episode(w, channels, frames[start:end], t0)
        t0 += int(end - start) * _STEP_NS
    w.finish()


def _write_episode(w, channels: dict, frames: TensorDict, t0: int) -> None:
    flat = frames.flatten_keys(_SEP)
    arrays = {k: v.numpy() for k, v in flat.items()}
    has = set(arrays)
    for i in range(frames.shape[0]):
        t = t0 + i * _STEP_NS
        row = {k: v[i] for k, v in arrays.items()}
        w.add_message(channels[FRAME_TOPIC], log_time=t, publish_time=t, data=_frame_bytes(row), sequence=i)
        ego = _SEP.join(keys.OBS_EGO)
        if ego in has:
            w.add_message(channels["/ego"], log_time=t, publish_time=t,
                          data=json.dumps(dict(zip(keys.EGO_FEATURES, map(float, row[ego]), strict=True))).encode())
        boxes, mask = _SEP.join(keys.AUX_BOXES), _SEP.join(keys.AUX_BOXES_MASK)
        if boxes in has and mask in has:
            w.add_message(channels["/objects"], log_time=t, publish_time=t, data=_scene(row[boxes], row[mask], t))
        plan = _SEP.join(keys.EXPERT_WAYPOINTS)
        if plan in has:
            w.add_message(channels["/expert/plan"], log_time=t, publish_time=t, data=_poses(row[plan], t))
        model = _SEP.join(keys.MODEL_WAYPOINTS)
        if model in has:
            w.add_message(channels["/model/plan"], log_time=t, publish_time=t, data=_poses(row[model], t))


def _mcap_files(src: str | os.PathLike) -> list[Path]:
    src = Path(src)
    files = sorted(src.glob("*.mcap")) if src.is_dir() else [src]
    if not files or not all(f.is_file() for f in files):
        raise FileNotFoundError(f"no .mcap file at {src}; pass an MCAP file or a directory of them")
    return files


def import_mcap(src: str | os.PathLike, storage_dir: str | os.PathLike) -> TaskStorage:
    """Rebuild a task storage from MCAP files written by :func:`export_mcap` (a file or a directory)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    storage_dir = check_new_storage(storage_dir)
    episodes: dict[int, list[dict[str, np.ndarray]]] = {}
    meta: dict | None = None
    for path in _mcap_files(src):
        try:
            with open(path, "rb") as f:
                reader = make_reader(f)
                for record in reader.iter_metadata():
                    if record.name == META_NAME:
                        meta = {k: json.loads(v) for k, v in record.metadata.items()}
                for _, channel, message in reader.iter_messages(topics=[FRAME_TOPIC]):
                    if channel.message_encoding != "dell-npz":
                        raise StorageError(f"{path}: {FRAME_TOPIC} has encoding {channel.message_encoding!r}, expected 'dell-npz'")
                    where = f"{path}: {FRAME_TOPIC} message {message.sequence}"
                    row = read_npz(message.data, where)
                    for k, v in row.items():
                        try:
                            keys.check_frames(k, v[None])
                        except ValueError as err:
                            raise StorageError(f"{where}: {err}") from None
                    episodes.setdefault(int(row[keys.EPISODE]), []).append(row)
        except StorageError:
            raise
        except (McapError, ValueError, OSError, KeyError, EOFError, TypeError) as err:
            what = "empty" if path.stat().st_size == 0 else "not a readable dell-rl MCAP log (truncated or another format)"
            raise StorageError(f"{path} is {what} ({type(err).__name__}: {err}); export it with "
                               "`dell data export-mcap`") from None
    if meta is None:
        raise StorageError(f"no '{META_NAME}' metadata in {src}: not written by `dell data export-mcap`")
    lacking = [k for k in ("ability", "episode_ids", "contract_version") if k not in meta]
    if lacking:
        raise StorageError(f"the '{META_NAME}' metadata in {src} lacks {lacking}: not written by `dell data export-mcap`")
    if meta.get("contract_version") != keys.CONTRACT_VERSION:
        raise StorageError(f"{src} was written under key contract v{meta.get('contract_version')}, this is v{keys.CONTRACT_VERSION}")
    order = [e for e in meta["episode_ids"] if e in episodes]
    missing = [e for e in meta["episode_ids"] if e not in episodes]
    seeds = dict(zip(meta["episode_ids"], meta["seeds"], strict=True)) if meta.get("seeds") else {}
    frames = None
    if order:
        rows = [r for e in order for r in sorted(episodes[e], key=lambda r: int(r[keys.STEP]))]
        try:
            flat = {k: torch.from_numpy(np.stack([r[k] for r in rows])) for k in rows[0]}
        except (KeyError, ValueError) as err:
            raise StorageError(f"{src}: the frames do not share their keys and shapes ({type(err).__name__}: "
                               f"{err}); export the storage again with `dell data export-mcap`") from None
        frames = TensorDict(flat, batch_size=[len(rows)]).unflatten_keys(_SEP)
    with building(storage_dir) as tmp:  # complete or absent, even if the import is killed
        st = TaskStorage.create(tmp, meta["ability"], capacity=max(1, sum(len(episodes[e]) for e in order)),
                                env_config=meta.get("env_config"), config_hash=meta.get("config_hash"),
                                target_frames=meta.get("target_frames"))
        if frames is not None:
            st.append(frames, [(e, int(seeds.get(e, -1)), len(episodes[e])) for e in order])
        st.update_meta(next_route=meta.get("next_route", 0), rounds=meta.get("rounds", []),
                       complete=bool(meta.get("complete")) and not missing,
                       imported_from=str(src), missing_episodes=missing)
        del st
    return TaskStorage.open(storage_dir)
