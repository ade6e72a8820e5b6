"""Fixtures for the report tests: a synthetic 16-model study with a known correlation structure."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from loopgap.config import CorrelateConfig
from loopgap.pipeline.correlations import CorrelationStudy, ExcludedEpisode, ModelTable, run_study


def synthetic_table(n_models: int = 16, seed: int = 0) -> ModelTable:
    """Models driven by one latent quality q; metrics track q with noise that grows down the list.

    DS rises with q, #collisions falls; NDS is the least noisy detection metric, AP and AOS noisier,
    ADE/FDE (lower is better) noisier still, so |r| with DS ranks roughly NDS > AP > AOS > ADE > FDE.
    """
    rng = np.random.default_rng(seed)
    q = np.linspace(0.0, 1.0, n_models)
    rng.shuffle(q)

    def noisy(a: float, b: float, sd: float) -> np.ndarray:
        return a + b * q + rng.normal(0.0, sd, n_models)

    offline = {
        "AP": noisy(0.25, 0.5, 0.06),
        "AOS": noisy(0.2, 0.45, 0.09),
        "NDS": noisy(0.3, 0.45, 0.035),
        "NDS-noATE": noisy(0.3, 0.45, 0.04),
        "NDS-noASE": noisy(0.3, 0.45, 0.04),
        "NDS-noAOE": noisy(0.3, 0.45, 0.038),
        "NDS-noAVE": noisy(0.3, 0.45, 0.04),
        "NDS-noTP": noisy(0.25, 0.5, 0.05),
        "ID-AP": noisy(0.3, 0.5, 0.07),
        "ID-NDS": noisy(0.35, 0.45, 0.06),
        "ATE": noisy(0.5, -0.25, 0.04),
        "ASE": noisy(0.3, -0.1, 0.05),
        "AOE": noisy(0.6, -0.3, 0.12),
        "AVE": noisy(1.2, -0.4, 0.15),
        "ADE": noisy(1.5, -0.9, 0.22),
        "FDE": noisy(2.5, -1.4, 0.5),
        "AP@0-20m": noisy(0.35, 0.5, 0.05),
        "AP@20-40m": noisy(0.2, 0.5, 0.1),
    }
    ds = noisy(30.0, 45.0, 3.0)
    collisions = np.round(np.clip(noisy(60.0, -45.0, 4.0), 0.0, None))
    online = {
        "DS": ds,
        "collisions": collisions,
        "RC": np.clip(noisy(60.0, 35.0, 5.0), 0.0, 100.0),
        "IS": np.clip(noisy(0.4, 0.4, 0.05), 0.0, 1.0),
    }
    models = tuple(f"det{i:02d}" for i in range(n_models))
    return ModelTable(models=models, offline=offline, online=online)


EXCLUDED = (
    ExcludedEpisode(episode_id="a1b2c3", model="det03", route="route_07", reason="incomplete"),
    ExcludedEpisode(episode_id="d4e5f6", model="det11", route="route_21", reason="no outcome"),
)


@pytest.fixture(scope="session")
def make_table() -> Callable[..., ModelTable]:
    """The synthetic-table factory, for tests that need another size or seed."""
    return synthetic_table


@pytest.fixture(scope="session")
def excluded() -> tuple[ExcludedEpisode, ...]:
    return EXCLUDED


@pytest.fixture(scope="session")
def table() -> ModelTable:
    return synthetic_table()


@pytest.fixture(scope="session")
def study(table: ModelTable) -> CorrelationStudy:
    return run_study(table, CorrelateConfig(n_resamples=500))
