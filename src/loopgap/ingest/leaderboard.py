"""CARLA leaderboard 1.0 results JSON (``_checkpoint.records[]``) to ``outcomes`` rows.

One row per record (FIELD-NOTES §4): ``scores.score_composed`` (DS), ``score_route`` (RC), ``score_penalty``
(IS); the infraction counts are the lengths of the ``infractions`` lists, with #collisions =
``collisions_vehicle + collisions_pedestrian + collisions_layout``. The route comes from ``route_id``
(``RouteScenario_<id>``, kept whole as the route id; 2.x adds ``_repK``); a route seen again in the same file
is the next repetition. The model comes from the caller (``--model``) or the file's directory name. Global
figures are recomputed from the records (the global DS is the mean of per-route DS; per-km rates from
Σ infractions / Σ km driven), never taken from ``global_record``, whose per-km rates are wrong in the
transfuser/PlanT copies.

Every row carries ``recorded_at``, the file's modification time when it was ingested: a checkpoint has no
time of its own (``checkpoint_tools`` rewrites the whole file after each route), so of two runs of one
model and route the file written last is the newest run, which the ``outcome`` view keeps
(:mod:`loopgap.store.views`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
import pyarrow as pa

from loopgap import routes
from loopgap.errors import CorruptLogError
from loopgap.ingest.outcome import with_recorded_at

#: ``RouteScenario_<id>`` with 2.x's ``_rep<k>``: the route id is the name without the repetition suffix, as the
#: leaderboard names the route (loopgap.routes: a log's route index 12 reads as RouteScenario_12 and pairs).
_ROUTE = re.compile(r"^(RouteScenario_.+?)(?:_rep(\d+))?$", re.DOTALL)
#: outcomes column <- leaderboard infraction list.
INFRACTIONS = {
    "collisions_vehicle": "collisions_vehicle",
    "collisions_pedestrian": "collisions_pedestrian",
    "collisions_static": "collisions_layout",
    "red_light": "red_light",
    "stop_sign": "stop_infraction",
    "outside_route_lanes": "outside_route_lanes",
    "route_deviation": "route_dev",
    "blocked": "vehicle_blocked",
    "timeout": "route_timeout",
}


@dataclass(frozen=True)
class LeaderboardSummary:
    """Global figures recomputed from the records."""

    n_records: int
    driving_score: float
    route_completion: float
    infraction_penalty: float
    collisions: int
    km_driven: float
    collisions_per_km: float


def is_leaderboard(doc: Any) -> bool:
    """Whether a parsed JSON document is a leaderboard results file."""
    return isinstance(doc, dict) and isinstance(doc.get("_checkpoint"), dict) \
        and isinstance(doc["_checkpoint"].get("records"), list)


def _num(rec: dict[str, Any], where: str, key: str, path: str, i: int) -> float:
    try:
        value = rec[where][key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError
        return float(value)
    except (KeyError, TypeError):
        raise CorruptLogError(path, f"record {i}: missing or non-numeric {where}.{key}") from None


def parse_leaderboard(doc: dict[str, Any], path: str, model: str, source_id: str,
                      mtime_ns: int) -> tuple[pa.Table, LeaderboardSummary]:
    """Outcome rows and recomputed global figures of a results file.

    Args:
        doc: The parsed JSON.
        path: For error messages.
        model: The model the results belong to.
        source_id: SHA-256 of the file.
        mtime_ns: The file's ``st_mtime_ns`` (the rows' ``recorded_at``).

    Returns:
        The ``outcomes`` rows (``episode_id`` still null) and the recomputed summary.

    Raises:
        CorruptLogError: A record without a parsable route id, scores or infraction lists.
    """
    records = doc["_checkpoint"]["records"]
    cols: dict[str, list[Any]] = {k: [] for k in (
        "route_id", "repetition", "status", "driving_score", "route_completion", "infraction_penalty",
        *INFRACTIONS, "collisions", "route_length_m", "duration_s")}
    seen: dict[str, int] = {}
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise CorruptLogError(path, f"record {i}: not an object")
        m = _ROUTE.match(str(rec.get("route_id", "")))
        if m is None:
            raise CorruptLogError(path, f"record {i}: route_id {rec.get('route_id')!r} is not "
                                  "'RouteScenario_<id>'")
        try:
            route = routes.route_id(m.group(1))
        except routes.RouteIdError as exc:
            raise CorruptLogError(path, f"record {i}: route_id {rec.get('route_id')!r}: {exc}") from None
        rep = int(m.group(2)) if m.group(2) is not None else seen.get(route, 0)
        seen[route] = rep + 1
        infractions = rec.get("infractions")
        if not isinstance(infractions, dict):
            raise CorruptLogError(path, f"record {i}: missing infractions")
        cols["route_id"].append(route)
        cols["repetition"].append(rep)
        cols["status"].append(str(rec.get("status", "")))
        cols["driving_score"].append(_num(rec, "scores", "score_composed", path, i))
        cols["route_completion"].append(_num(rec, "scores", "score_route", path, i))
        cols["infraction_penalty"].append(_num(rec, "scores", "score_penalty", path, i))
        for col, key in INFRACTIONS.items():
            items = infractions.get(key, [])
            if not isinstance(items, list):
                raise CorruptLogError(path, f"record {i}: infractions.{key} is not a list")
            cols[col].append(len(items))
        cols["collisions"].append(cols["collisions_vehicle"][-1] + cols["collisions_pedestrian"][-1]
                                  + cols["collisions_static"][-1])
        raw_meta = rec.get("meta")
        meta: dict[str, Any] = raw_meta if isinstance(raw_meta, dict) else {}
        cols["route_length_m"].append(float(meta.get("route_length", 0.0) or 0.0))
        cols["duration_s"].append(float(meta.get("duration_game", 0.0) or 0.0))
    n = len(records)
    table = pa.table({
        "episode_id": pa.nulls(n, pa.string()), "model": [model] * n,
        "route_id": pa.array(cols["route_id"], pa.string()), "repetition": pa.array(cols["repetition"], pa.int32()),
        "origin": ["leaderboard"] * n, "source_id": [source_id] * n,
        **{k: v for k, v in cols.items() if k not in ("route_id", "repetition")},
    })
    table = with_recorded_at(table, mtime_ns)
    km = sum(rc / 100.0 * length / 1000.0 for rc, length in zip(cols["route_completion"], cols["route_length_m"],
                                                                   strict=True))
    mean = (lambda xs: sum(xs) / len(xs) if xs else float("nan"))
    summary = LeaderboardSummary(
        n_records=n, driving_score=mean(cols["driving_score"]), route_completion=mean(cols["route_completion"]),
        infraction_penalty=mean(cols["infraction_penalty"]), collisions=sum(cols["collisions"]), km_driven=km,
        collisions_per_km=sum(cols["collisions"]) / km if km > 0 else float("nan"))
    return table, summary


def load_json(buf: bytes, path: str) -> Any:
    """Parse a JSON file's bytes.

    Raises:
        CorruptLogError: Not valid JSON.
    """
    try:
        return orjson.loads(buf)
    except orjson.JSONDecodeError as exc:
        raise CorruptLogError(path, f"not valid JSON ({exc})") from None


def model_from_location(path: str) -> str:
    """The model a results file belongs to when ``--model`` is not given: its directory's name."""
    return Path(path).resolve().parent.name
