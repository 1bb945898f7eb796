"""dell_rl.modules: the DeLL model and the TF++-style baseline as TensorDictModules.

Components (one concept per file): :class:`PerceptionBackbone`, :class:`AuxiliaryHeads`,
:class:`SceneDecoder`, the knowledge spaces (:class:`FeatureKnowledgeSpace`,
:class:`TrajectoryKnowledgeSpace`), :class:`FFEM`, :class:`TFEM`,
:class:`EvolutionaryTrajectoryDecoder`, the plain heads, the full models
(:class:`BaselineModel`, :class:`DeLLModel`, :func:`make_model`), the closed-loop
:class:`DrivingPolicy`, and the typed :class:`ModelConfig`.
"""

from dell_rl.modules import outputs
from dell_rl.modules.aux_heads import AuxiliaryHeads, bev_cell_of, semantic_grid_size
from dell_rl.modules.backbone import (
    EGO_SCALES,
    OBJECT_SCALES,
    BackboneOutput,
    PerceptionBackbone,
    normalize_ego,
    normalize_objects,
)
from dell_rl.modules.config import MODEL_SIZES, ModelConfig, load_model_config
from dell_rl.modules.enhancement import FFEM, TFEM, AnchorAttention, FrontDoorEnhancement
from dell_rl.modules.heads import WAYPOINT_SCALE_M, SpeedHead, WaypointHead, expected_speed
from dell_rl.modules.knowledge_space import (
    FeatureKnowledgeSpace,
    KnowledgeSpace,
    TrajectoryKnowledgeSpace,
)
from dell_rl.modules.model import AUX_OUT_KEYS, BaselineModel, DeLLModel, make_model
from dell_rl.modules.policy import DrivingPolicy
from dell_rl.modules.scene_decoder import SceneDecoder
from dell_rl.modules.trajectory_decoder import (
    OFFSET_SCALE_M,
    AnchorEmbedding,
    EvolutionaryTrajectoryDecoder,
    PlanningLayer,
)

__all__ = [
    "AUX_OUT_KEYS",
    "EGO_SCALES",
    "FFEM",
    "MODEL_SIZES",
    "OBJECT_SCALES",
    "OFFSET_SCALE_M",
    "TFEM",
    "WAYPOINT_SCALE_M",
    "AnchorAttention",
    "AnchorEmbedding",
    "AuxiliaryHeads",
    "BackboneOutput",
    "BaselineModel",
    "DeLLModel",
    "DrivingPolicy",
    "EvolutionaryTrajectoryDecoder",
    "FeatureKnowledgeSpace",
    "FrontDoorEnhancement",
    "KnowledgeSpace",
    "ModelConfig",
    "PerceptionBackbone",
    "PlanningLayer",
    "SceneDecoder",
    "SpeedHead",
    "TrajectoryKnowledgeSpace",
    "WaypointHead",
    "bev_cell_of",
    "expected_speed",
    "load_model_config",
    "make_model",
    "normalize_ego",
    "normalize_objects",
    "outputs",
    "semantic_grid_size",
]
