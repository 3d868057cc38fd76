"""The built-in synthetic V2X world (docs/world.md): an urban intersection, traffic and ray-cast LiDAR.

Public API:
- :func:`generate_world` yields :class:`~.records.SceneRecord` s one at a time, :func:`count_scenes` counts them;
- :func:`build_case_study_scene` builds the hand-made occlusion scene of the paper's Section IV-D (Fig. 11);
- :func:`cast_lidar` casts one LiDAR scan against the ground, buildings and oriented vehicle boxes;
- :func:`occlusion_stats` measures how much the ego misses and the collaborators recover.
The V2X-Sim-layout writer (``world.v2xsim_writer``) turns the records into files.
"""

from .case_study import TARGETS as CASE_STUDY_TARGETS
from .case_study import build_case_study_scene, case_study_visibility
from .generate import count_frames, count_scenes, generate_scene, generate_world, scene_plan
from .lidar import beam_pattern, cast_lidar
from .records import AgentFrame, AgentSpec, KeyframeRecord, ObjectBox, SceneRecord, WorldMap
from .stats import frame_visibility, occlusion_stats

__all__ = [
    "AgentFrame", "AgentSpec", "CASE_STUDY_TARGETS", "KeyframeRecord", "ObjectBox", "SceneRecord", "WorldMap",
    "beam_pattern", "build_case_study_scene", "case_study_visibility", "cast_lidar", "count_frames", "count_scenes",
    "frame_visibility", "generate_scene", "generate_world", "occlusion_stats", "scene_plan",
]
