"""The paper's modular driving stack: detection post-processing, Hungarian tracker, planner (torch), PID.

The same code drives online in :mod:`loopgap.sim` and can replay perception offline in the pipeline.
See ``docs/agent.md``.
"""

from loopgap.agent.controller import BicycleModel, ControllerConfig, PIDBank, PlantController, VehicleConfig
from loopgap.agent.planner import (
    NUM_WAYPOINTS,
    OBJECT_FIELDS,
    WAYPOINT_DT_S,
    Planner,
    PlannerConfig,
    RulePlanner,
    TorchScriptPlanner,
    load_torchscript_planner,
)
from loopgap.agent.postprocess import PostprocessConfig, nms_bev, postprocess
from loopgap.agent.tracker import Tracker, TrackerConfig, Tracks

__all__ = [
    "NUM_WAYPOINTS",
    "OBJECT_FIELDS",
    "WAYPOINT_DT_S",
    "BicycleModel",
    "ControllerConfig",
    "PIDBank",
    "Planner",
    "PlannerConfig",
    "PlantController",
    "PostprocessConfig",
    "RulePlanner",
    "TorchScriptPlanner",
    "Tracker",
    "TrackerConfig",
    "Tracks",
    "VehicleConfig",
    "load_torchscript_planner",
    "nms_bev",
    "postprocess",
]
