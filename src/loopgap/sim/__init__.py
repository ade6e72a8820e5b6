"""The closed-loop simulator: synthetic towns, routes and traffic, detector profiles, and the loop that drives
:mod:`loopgap.agent` and records every episode through :class:`loopgap.logs.EpisodeWriter`.

See ``docs/simulator.md``. The entry point is :func:`simulate_study`; :func:`summary_table` renders its
per-model summary (a :class:`loopgap.tabular.TableSpec`, :func:`summary_spec`).
"""

from loopgap.sim.detector import DEFAULT_MODELS, PROFILES, DetectorProfile, get_profile
from loopgap.sim.episode import EpisodeOutcome
from loopgap.sim.study import ModelSummary, SimulationResult, episode_path, resolve_models, simulate_study
from loopgap.sim.summary import DEMO_STUDY, simulate_demo, summary_spec, summary_table

__all__ = [
    "DEFAULT_MODELS",
    "DEMO_STUDY",
    "PROFILES",
    "DetectorProfile",
    "EpisodeOutcome",
    "ModelSummary",
    "SimulationResult",
    "episode_path",
    "get_profile",
    "resolve_models",
    "simulate_demo",
    "simulate_study",
    "summary_spec",
    "summary_table",
]
