"""The 16 study profiles must drive differently: DS and collisions spread across them (a reduced demo study:
4 of its 12 routes, same length)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console

from loopgap.sim import DEFAULT_MODELS, DEMO_STUDY, simulate_study, summary_table


def test_profiles_differ_in_driving(tmp_path: Path) -> None:
    res = simulate_study(tmp_path, models=16, routes=4, route_length_m=float(DEMO_STUDY["route_length_m"]), jobs=2)
    summ = {s.model: s for s in res.by_model()}
    assert list(summ) == list(DEFAULT_MODELS)
    ds = np.array([s.mean_ds for s in summ.values()])
    collisions = [s.collisions for s in summ.values()]
    assert ds.max() - ds.min() >= 20.0
    assert len(set(collisions)) >= 3
    # Half-trained checkpoints drive worse on average than fully trained ones.
    half = np.mean([summ[m].mean_ds for m in DEFAULT_MODELS if m.endswith("@36h")])
    full = np.mean([summ[m].mean_ds for m in DEFAULT_MODELS if m.endswith("@72h")])
    assert half < full
    # The closing table shows every model with its numbers.
    console = Console(width=120, record=True)
    console.print(summary_table(res))
    text = console.export_text()
    for m in DEFAULT_MODELS:
        assert m in text
    assert f"{summ['pointpillars@36h'].mean_ds:.1f}" in text
