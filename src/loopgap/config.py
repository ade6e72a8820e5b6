"""Configuration: ``loopgap.toml`` parsed into frozen dataclasses.

Every default is the study's value (Schreier et al., ICCV 2023 workshops; ARCHITECTURE.md). A file only
overrides what it names, section by section::

    [metrics]
    max_range_m = 40.0

    [sim]
    routes = 12

Unknown sections or keys, and values of the wrong type, are a :class:`~loopgap.errors.ConfigError` that names
the key. :func:`load_config` also records where each effective value came from (default, file or
environment), which ``loopgap config show`` prints.

Sections are owned by the layer that uses them; add a field to your section, with the study's value as its
default and a ``#:`` comment that says what it is and in which unit.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from loopgap.errors import ConfigError, LoopgapError

#: Environment variable that overrides ``store.root``.
STORE_ENV = "LOOPGAP_STORE"
#: Environment variable that fills an empty ``executor.scheduler``.
DASK_SCHEDULER_ENV = "LOOPGAP_DASK_SCHEDULER"
#: Configuration file looked up in the working directory when none is given.
DEFAULT_CONFIG_FILE = "loopgap.toml"


@dataclass(frozen=True)
class StoreConfig:
    """Where the Parquet store lives."""

    #: Store root (local path). ``$LOOPGAP_STORE`` overrides the default.
    root: str = "./loopgap-store"


@dataclass(frozen=True)
class IngestConfig:
    """Ingest of MCAP logs and leaderboard JSON."""

    #: Worker processes for ``loopgap ingest``; 0 means one per core.
    jobs: int = 0
    #: Log directories the batch job (``loopgap recompute``, ``loopgap schedule``) ingests from before it
    #: recomputes: new and changed logs are ingested, unchanged ones skipped by path, size and mtime. Relative
    #: paths are relative to the working directory; a cron job should name absolute ones. Empty: the job only
    #: recomputes what ``loopgap ingest`` stored.
    log_dirs: tuple[str, ...] = ()
    #: Topic table for logs not written by loopgap: table name -> topic in the foreign log.
    adapter_topics: dict[str, str] = field(default_factory=dict)
    #: Largest uncompressed size a chunk may declare, in MiB: what one file may make a worker allocate.
    max_chunk_uncompressed_mb: int = 1024
    #: A chunk may also declare at most this many times its file's size (zstd packs 1 GiB of zeros in 40 KB;
    #: real episode chunks expand 3-10 times).
    max_chunk_ratio: int = 256

    def __post_init__(self) -> None:
        # 0 or less would quarantine every log, which is never what a user means.
        for name in ("max_chunk_uncompressed_mb", "max_chunk_ratio"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)}")
        if self.jobs < 0:
            raise ValueError(f"jobs must be >= 0 (0: one per core), got {self.jobs}")


@dataclass(frozen=True)
class AgentConfig:
    """The modular driving stack: post-processing, tracker, planner, controller (the study's settings)."""

    #: Detections below this score are dropped before NMS.
    score_threshold: float = 0.3
    #: Class-wise NMS on rotated BEV IoU above this value.
    nms_iou: float = 0.2
    #: Only tracks seen in this many consecutive frames reach the planner.
    min_track_hits: int = 4
    #: Classes the planner sees (PlanT sees vehicles only).
    planner_classes: tuple[str, ...] = ("car",)
    #: Tracker gate: largest BEV centre distance of a track-detection association for cars, in m.
    tracker_gate_car_m: float = 3.0
    #: Tracker gate for pedestrians, in m.
    tracker_gate_pedestrian_m: float = 1.5
    #: A track missed in more consecutive frames than this dies (it coasts until then).
    tracker_max_misses: int = 2
    #: The planner: ``rule`` (the built-in IDM planner) or the path of a TorchScript planner file.
    planner: str = "rule"
    #: Whether the planner is told about stop signs. The study's PlanT has privileged access to the ego lane
    #: and the traffic-light state only (paper, section 3), so by default it stops for red lights but not for
    #: stop signs; ``true`` gives it the stop sign as a second privileged hazard.
    obey_stop_signs: bool = False


@dataclass(frozen=True)
class SimConfig:
    """The closed-loop simulator's default study (Longest6-like)."""

    #: Number of detector profiles (16 = 8 architectures x 2 checkpoints).
    models: int = 16
    #: Number of routes (Longest6 has 36: 6 towns x 6 routes).
    routes: int = 36
    #: Route length in metres.
    route_length_m: float = 1000.0
    #: Simulation and logging rate in Hz.
    hz: float = 10.0
    #: Base seed; scenarios are seeded per route from it.
    seed: int = 0
    #: Repetitions of every (model, route) (Longest6 evaluations commonly use 1 or 3).
    repetitions: int = 1
    #: Ground truth is logged (and detectable) within this BEV radius of the ego, in m.
    gt_radius_m: float = 60.0
    #: Leaderboard 1.0 "blocked" standstill time (speed < 0.1 m/s), in s, for a route of
    #: ``blocked_reference_m``; scaled linearly to the route length (at least 15 s).
    blocked_time_s: float = 180.0
    #: Route length at which ``blocked_time_s`` applies unscaled (Longest6's mean route, ~1.5 km), in m.
    blocked_reference_m: float = 1500.0
    #: Route timeout = ``timeout_s_per_m`` x length + ``timeout_offset_s`` (leaderboard 1.0).
    timeout_s_per_m: float = 0.8
    #: Route timeout offset, in s.
    timeout_offset_s: float = 5.0
    #: Multiplier on every town's traffic density (Longest6 spawns vehicles densely; 2 gives about one interaction
    #: every 100 m).
    traffic_density: float = 2.0
    #: Fraction of pedestrians who cross without looking, timed to meet the ego (Longest6's "dynamic object
    #: crossing" scenarios). 0.05 of the ~8 pedestrians per km at the default density is about one careless
    #: pedestrian per 2.5 km, roughly one per Longest6 route. The default planner, like PlanT, does not see
    #: pedestrians, so these collisions depend on the detector only through the ego's speed.
    jaywalkers: float = 0.05
    #: Multiplier of a stop-sign infraction. Longest6 as PlanT scores it (``statistics_manager_local.py`` with
    #: ``BENCHMARK=longest6``) lists the infraction but multiplies by 1.0; the leaderboard 1.0 default is 0.8.
    stop_sign_penalty: float = 1.0
    #: Worker processes of ``loopgap simulate``; 0 means one per core.
    jobs: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.stop_sign_penalty <= 1.0:
            raise ValueError(f"stop_sign_penalty must be in [0, 1], got {self.stop_sign_penalty}")


#: Named evaluation ranges (``[metrics] max_range_m = "devkit"``), class -> metres; ``*`` is every other class.
#: "devkit" is nuScenes' ``detection_cvpr_2019`` ``class_range`` (nuscenes-devkit, eval/detection/configs).
RANGE_PRESETS: dict[str, dict[str, float]] = {
    "study": {"*": 50.0},
    "devkit": {"car": 50.0, "truck": 50.0, "bus": 50.0, "trailer": 50.0, "construction_vehicle": 50.0,
               "pedestrian": 40.0, "motorcycle": 40.0, "bicycle": 40.0, "traffic_cone": 30.0, "barrier": 30.0},
    "kitti": {"*": math.inf},
}


@dataclass(frozen=True)
class MetricsConfig:
    """Offline detection and planner metrics (see docs/metrics.md)."""

    #: Evaluation range (BEV distance from the ego; an object is kept when d < range): one number for every
    #: class, a table of class -> metres naming every evaluated class, or a preset of :data:`RANGE_PRESETS`:
    #: "study" (50 m for every class, the study's), "devkit" (the nuScenes devkit's ``class_range``: car 50 m,
    #: pedestrian 40 m) or "kitti" (no limit: KITTI's eval has no range filter). ``inf`` means no limit.
    max_range_m: float | dict[str, float] | str = 50.0
    #: Evaluated classes, in order; a box's class code is its index here (ARCHITECTURE.md: car, pedestrian).
    classes: tuple[str, ...] = ("car", "pedestrian")
    #: Source class name (CARLA or ours) -> evaluated class; names not listed are not evaluated.
    class_aliases: dict[str, str] = field(
        default_factory=lambda: {
            "car": "car",
            "vehicle": "car",
            "pedestrian": "pedestrian",
            "walker": "pedestrian",
        }
    )
    #: Edges of the distance bins in metres (0-20, 20-40, 40-50 m); each bin keeps lo <= d < hi, capped at the
    #: class's range, and the last bin ends at the class's range whatever the last edge (so that every object
    #: in range is in exactly one bin). A bin that starts at or beyond every class's range is left out.
    distance_bins_m: tuple[float, ...] = (0.0, 20.0, 40.0, 50.0)
    #: KITTI protocol: 3D IoU a true positive must exceed, per class (KITTI's strict setting).
    kitti_min_overlap: dict[str, float] = field(default_factory=lambda: {"car": 0.7, "pedestrian": 0.5})
    #: KITTI protocol: number of score thresholds (41 -> R40 averages points 1..40).
    kitti_num_sample_pts: int = 41
    #: nuScenes protocol: BEV centre distance a match must stay strictly below, in metres (the study: 1 m).
    nusc_dist_th_m: float = 1.0
    #: nuScenes protocol: recall below which precision and TP errors are not averaged.
    nusc_min_recall: float = 0.1
    #: nuScenes protocol: precision subtracted before averaging (AP = mean(max(0, p - 0.1)) / 0.9).
    nusc_min_precision: float = 0.1
    #: TP error terms of NDS, out of "ATE", "ASE", "AOE", "AVE" (the study drops AAE).
    nds_tp_metrics: tuple[str, ...] = ("ATE", "ASE", "AOE", "AVE")
    #: "study": NDS = AP/2 + mean(TP scores)/2; "devkit": (w * AP + sum(TP scores)) / (w + n).
    nds_weighting: str = "study"
    #: The devkit's ``mean_ap_weight`` w, used when ``nds_weighting = "devkit"``.
    nds_mean_ap_weight: float = 5.0
    #: Inverse-distance weighting: w = 1 / max(d, id_min_distance_m) ** id_power (d = BEV distance to ego, m).
    id_min_distance_m: float = 1.0
    #: Exponent of the inverse-distance weight (1 = the study's 1 / d).
    id_power: float = 1.0
    #: A class without ground truth: "devkit" = AP 0 and TP errors 1, counted in class means (nuScenes and
    #: KITTI); "skip" = left out of class means (its own values are NaN).
    absent_class: str = "devkit"
    #: Classes whose own headline metrics (whole range: ``AP[car]``, ``AOS[car]``, ``NDS[car]`` and the ID-AP,
    #: ID-NDS variants; ``stages.CLASS_CORRELATED_METRICS``) are correlated beside the class means. Cars by
    #: default: the planner (PlanT, and loopgap's agent: ``[agent] planner_classes``) reacts to vehicles only,
    #: while the headline AP, AOS and NDS average cars and pedestrians as the study does, so the
    #: report can show whether the class mean helps or hurts.
    correlated_classes: tuple[str, ...] = ("car",)

    def __post_init__(self) -> None:
        self.class_ranges_m  # noqa: B018 - raises on a bad max_range_m
        unknown = [c for c in self.correlated_classes if c not in self.classes]
        if unknown:
            raise ValueError(f"correlated_classes names {unknown[0]!r}, which is not evaluated (classes: "
                             f"{', '.join(self.classes)})")
        if self.nds_weighting not in ("study", "devkit"):
            raise ValueError(f"nds_weighting must be 'study' or 'devkit', got {self.nds_weighting!r}")
        if self.absent_class not in ("devkit", "skip"):
            raise ValueError(f"absent_class must be 'devkit' or 'skip', got {self.absent_class!r}")
        unknown = sorted(set(self.nds_tp_metrics) - {"ATE", "ASE", "AOE", "AVE"})
        if unknown:
            raise ValueError(f"unknown NDS TP metric {unknown[0]!r} (known: ATE, ASE, AOE, AVE)")
        missing = sorted(set(self.classes) - set(self.kitti_min_overlap))
        if missing:
            raise ValueError(f"kitti_min_overlap has no value for class {missing[0]!r}")
        edges = self.distance_bins_m
        if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:], strict=False)) or edges[0] < 0:
            raise ValueError(f"distance_bins_m must be >= 2 increasing edges from >= 0, got {edges}")
        if self.id_min_distance_m <= 0:
            raise ValueError(f"id_min_distance_m must be > 0, got {self.id_min_distance_m}")
        if not 0 <= self.nusc_min_precision < 1 or not 0 <= self.nusc_min_recall <= 1:
            raise ValueError("nusc_min_precision must be in [0, 1) and nusc_min_recall in [0, 1]")
        if self.kitti_num_sample_pts < 2:
            raise ValueError(f"kitti_num_sample_pts must be >= 2, got {self.kitti_num_sample_pts}")

    @property
    def class_ranges_m(self) -> tuple[float, ...]:
        """The evaluation range of every class, in :attr:`classes` order (``max_range_m`` resolved).

        Raises:
            ValueError: An unknown preset, a class without a range (or a range for a class not evaluated),
                or a range that is not > 0.
        """
        spec = self.max_range_m
        if isinstance(spec, str):
            if spec not in RANGE_PRESETS:
                raise ValueError(f"max_range_m: unknown preset {spec!r} (known: {', '.join(RANGE_PRESETS)})")
            preset = RANGE_PRESETS[spec]
            missing = [c for c in self.classes if c not in preset and "*" not in preset]
            if missing:
                raise ValueError(f"max_range_m preset {spec!r} has no range for class {missing[0]!r}; give a "
                                 "table of class -> metres instead")
            ranges = tuple(float(preset.get(c, preset.get("*", math.nan))) for c in self.classes)
        elif isinstance(spec, dict):
            missing = [c for c in self.classes if c not in spec]
            extra = sorted(set(spec) - set(self.classes))
            if missing or extra:
                what = f"has no range for class {missing[0]!r}" if missing else f"names class {extra[0]!r}, " \
                    f"which is not evaluated (classes: {', '.join(self.classes)})"
                raise ValueError(f"max_range_m {what}")
            ranges = tuple(float(spec[c]) for c in self.classes)
        else:
            ranges = (float(spec),) * len(self.classes)
        for c, r in zip(self.classes, ranges, strict=True):
            if not r > 0:  # also refuses nan, which would keep no object at all
                shown = f"{r} for {c!r}" if isinstance(spec, dict | str) else f"{r}"
                raise ValueError(f"max_range_m must be > 0 (inf for no limit), got {shown}")
        return ranges


@dataclass(frozen=True)
class CorrelateConfig:
    """Per-model aggregation and correlation (see docs/report.md)."""

    #: Seed of every bootstrap.
    seed: int = 0
    #: Bootstrap resamples (of models) per confidence interval. 2000 is the usual floor for percentile
    #: intervals (Efron & Tibshirani 1993, ch. 13); the whole study takes well under a second with it.
    n_resamples: int = 2000
    #: Coverage of every confidence interval.
    confidence_level: float = 0.95
    #: Correlation coefficients computed for every (metric, outcome) pair.
    methods: tuple[str, ...] = ("pearson", "spearman", "kendall")
    #: The coefficient of Table 1, the figures and the comparisons (the paper reports Pearson's r).
    primary_method: typing.Literal["pearson", "spearman", "kendall"] = "pearson"
    #: Online outcomes correlated against (those present in the data): driving score, #collisions,
    #: route completion, infraction score.
    outcomes: tuple[str, ...] = ("DS", "collisions", "RC", "IS")
    #: Metric pairs (A, B) always compared on every outcome, besides the best metric against all others.
    comparisons: tuple[tuple[str, str], ...] = (
        ("NDS", "AP"),
        ("NDS-noTP", "AP"),
        ("ID-AP", "AP"),
        ("ID-NDS", "NDS"),
    )
    #: Routes with fewer models than this are left out of the within-route rank agreement.
    min_models_per_route: int = 3

    def __post_init__(self) -> None:
        if self.n_resamples < 0:
            raise ValueError(f"n_resamples must be >= 0, got {self.n_resamples}")
        if not 0.0 < self.confidence_level < 1.0:
            raise ValueError(f"confidence_level must lie in (0, 1), got {self.confidence_level}")
        unknown = sorted(set(self.methods) - {"pearson", "spearman", "kendall"})
        if unknown:
            raise ValueError(f"unknown correlation method {unknown[0]!r} (known: pearson, spearman, kendall)")
        if self.primary_method not in self.methods:
            raise ValueError(f"primary_method {self.primary_method!r} must be one of methods {self.methods}")
        if self.min_models_per_route < 2:
            raise ValueError(f"min_models_per_route must be >= 2, got {self.min_models_per_route}")


@dataclass(frozen=True)
class ReportConfig:
    """The report."""

    #: Output directory of ``loopgap report`` when ``--out`` is not given (relative to the store root).
    out_dir: str = "report"
    #: Rows of Table 1, the paper's base metrics (those present are shown, sorted by |r| with DS).
    table1_metrics: tuple[str, ...] = ("NDS", "AP", "ADE", "AOS", "FDE")
    #: The two outcomes of Table 1 and of the correlation-summary figure (x axis, y axis).
    table1_outcomes: tuple[str, ...] = ("DS", "collisions")
    #: The class set of Table 1's leading columns, which its rows are sorted by: "all" (the class mean over
    #: ``[metrics] classes``, the study's Table 1) or a class of ``[metrics] correlated_classes`` ("car": what
    #: the planner sees). The other variants are shown beside it.
    table1_headline: str = "all"
    #: Metrics in the correlation-summary figure, the bar chart and the scatter grid (the paper's Figure 2:
    #: Table 1 plus the inverse-distance variants); those present are shown.
    summary_metrics: tuple[str, ...] = ("NDS", "AP", "AOS", "ID-AP", "ID-NDS", "ADE", "FDE")
    #: Resolution of the PNG figures, in dots per inch.
    figure_dpi: int = 150
    #: Formats every figure is written in.
    figure_formats: tuple[str, ...] = ("png", "svg")

    def __post_init__(self) -> None:
        if len(self.table1_outcomes) != 2:
            raise ValueError(f"table1_outcomes must name two outcomes, got {self.table1_outcomes}")
        unknown = sorted(set(self.figure_formats) - {"png", "svg", "pdf"})
        if unknown:
            raise ValueError(f"unknown figure format {unknown[0]!r} (known: png, svg, pdf)")
        if self.figure_dpi < 50:
            raise ValueError(f"figure_dpi must be >= 50, got {self.figure_dpi}")


#: Units a ``query.memory_limit`` may use (DuckDB's own; powers of 1000 or of 1024).
MEMORY_UNITS = ("KB", "MB", "GB", "TB", "KiB", "MiB", "GiB", "TiB")


@dataclass(frozen=True)
class QueryConfig:
    """Limits of every SQL query over a store: ``loopgap query`` and ``Store.sql`` (docs/security.md)."""

    #: A query still running after this many seconds is interrupted (``loopgap query --timeout``).
    timeout_s: float = 60.0
    #: DuckDB's memory cap per query, with a unit (``"4GiB"``); "" means half of the memory this process may
    #: use (its cgroup's limit when that is below the machine's RAM).
    memory_limit: str = ""
    #: DuckDB threads per query; 0 means every core this process may run on.
    threads: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.timeout_s < float("inf"):
            raise ValueError(f"timeout_s must be a positive number of seconds, got {self.timeout_s}")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0 (0: every core), got {self.threads}")
        if self.memory_limit:
            number = self.memory_limit.rstrip("KMGTiBb")
            unit = self.memory_limit[len(number):]
            try:
                ok = float(number) > 0 and unit in MEMORY_UNITS
            except ValueError:
                ok = False
            if not ok:
                raise ValueError(f"memory_limit must be a size such as '4GiB' or '512MB' (units: "
                                 f"{', '.join(MEMORY_UNITS)}), got {self.memory_limit!r}")


#: Executors of ``[executor] kind`` (see :mod:`loopgap.executors`).
EXECUTOR_KINDS = ("local", "dask")
#: Address schemes a Dask scheduler listens on (``distributed.comm``'s: tcp, tls, websockets, UCX).
SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss", "ucx")


@dataclass(frozen=True)
class ExecutorConfig:
    """Where ingest and the per-episode stages run (docs/scale-out.md); the store-wide stages always run here."""

    #: "local": a pool of worker processes on this machine (``--jobs``); "dask": the workers of a Dask
    #: distributed cluster (``pip install 'loopgap[dask]'``), which decide the parallelism. Every worker must
    #: reach the store at the same path (a shared filesystem).
    kind: str = "local"
    #: The Dask scheduler's address, ``tcp://HOST:PORT`` (``dask scheduler`` prints it). ``$LOOPGAP_DASK_SCHEDULER``
    #: fills an empty one.
    scheduler: str = ""

    def __post_init__(self) -> None:
        if self.kind not in EXECUTOR_KINDS:
            raise ValueError(f"kind must be one of {', '.join(map(repr, EXECUTOR_KINDS))}, got {self.kind!r}")
        if self.scheduler:
            check_scheduler(self.scheduler)


def check_scheduler(address: str) -> str:
    """A Dask scheduler address as given, if it reads as one (``tcp://HOST:PORT``).

    Raises:
        ValueError: One line naming the address and the form expected.
    """
    scheme, sep, rest = address.partition("://")
    host, colon, port = rest.rpartition(":")
    if not (sep and scheme in SCHEDULER_SCHEMES and colon and host.strip("[]") and port.isdigit()
            and 0 < int(port) < 65536):
        raise ValueError(f"scheduler must be an address such as tcp://HOST:8786 (schemes: "
                         f"{', '.join(SCHEDULER_SCHEMES)}), got {address!r}")
    return address


@dataclass(frozen=True)
class AppConfig:
    """The whole configuration; the CLI builds it once and passes slices down."""

    store: StoreConfig = field(default_factory=StoreConfig)
    ingest: IngestConfig = field(default_factory=IngestConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    correlate: CorrelateConfig = field(default_factory=CorrelateConfig)
    report: ReportConfig = field(default_factory=ReportConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)


@dataclass(frozen=True)
class LoadedConfig:
    """An :class:`AppConfig` plus, per dotted key, where its value came from."""

    config: AppConfig
    sources: dict[str, str]
    path: Path | None


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _same_kind(value: Any, hint: Any) -> bool:
    """Whether ``value`` is of the kind ``hint`` takes: a number, a string, a list or a table."""
    origin = typing.get_origin(hint)
    if hint in (float, int):
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str or hint is bool:
        return isinstance(value, hint)
    if origin is dict:
        return isinstance(value, dict)
    if origin is tuple:
        return isinstance(value, list | tuple)
    return False


def _coerce(value: Any, hint: Any, key: str, source: str) -> Any:
    """Check ``value`` against the annotation ``hint``; return it converted (list -> tuple, int -> float)."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"expected a number, got {type(value).__name__} {value!r}", source)
        if math.isnan(value):  # TOML has a nan literal; no setting means "not a number"
            raise ConfigError(key, "expected a number, got nan", source)
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {type(value).__name__} {value!r}", source)
        return value
    if hint is bool or hint is str:
        if not isinstance(value, hint):
            raise ConfigError(key, f"expected {hint.__name__}, got {type(value).__name__} {value!r}", source)
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(key, f"expected a list, got {type(value).__name__} {value!r}", source)
        item = args[0] if args else Any
        return tuple(_coerce(v, item, f"{key}[{i}]", source) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a table, got {type(value).__name__} {value!r}", source)
        kt, vt = args if args else (Any, Any)
        return {_coerce(k, kt, key, source): _coerce(v, vt, f"{key}.{k}", source) for k, v in value.items()}
    if origin in (typing.Union, types.UnionType):
        # A value of one option's kind (a number, a table, a string) is checked against that option alone, so
        # that its error is the one reported ("expected a number, got nan", not every option's complaint).
        kinds = [o for o in args if _same_kind(value, o)]
        if len(kinds) == 1:
            return _coerce(value, kinds[0], key, source)
        errors = []
        for option in args:
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return _coerce(value, option, key, source)
            except ConfigError as exc:
                errors.append(exc.problem)
        raise ConfigError(key, "; ".join(errors) or f"unexpected value {value!r}", source)
    if typing.get_origin(hint) is typing.Literal:
        if value not in args:
            raise ConfigError(key, f"expected one of {', '.join(map(repr, args))}, got {value!r}", source)
        return value
    return value


def _build_section(cls: type, data: Any, section: str, source: str, sources: dict[str, str]) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(section, f"expected a table [{section}], got {type(data).__name__}", source)
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"{section}.{unknown[0]}", f"unknown key (known: {', '.join(sorted(names))})", source
        )
    values = {}
    for name, raw in data.items():
        values[name] = _coerce(raw, hints[name], f"{section}.{name}", source)
        sources[f"{section}.{name}"] = source
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(section, str(exc), source) from exc


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> LoadedConfig:
    """Build the configuration from a parsed TOML document.

    Args:
        data: The document, ``{section: {key: value}}``.
        source: Name of where it came from, for error messages and ``config show``.

    Returns:
        The effective configuration and the source of every value.

    Raises:
        ConfigError: An unknown section or key, or a value of the wrong type.
    """
    sources: dict[str, str] = {}
    sections = {f.name: f for f in dataclasses.fields(AppConfig)}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(unknown[0], f"unknown section (known: {', '.join(sections)})", source)
    hints = _hints(AppConfig)
    built = {name: _build_section(hints[name], data[name], name, source, sources) for name in data}
    config = AppConfig(**built)
    env_root = os.environ.get(STORE_ENV)
    if env_root:
        config = dataclasses.replace(config, store=dataclasses.replace(config.store, root=env_root))
        sources["store.root"] = f"${STORE_ENV}"
    env_scheduler = os.environ.get(DASK_SCHEDULER_ENV)
    if env_scheduler and not config.executor.scheduler:
        try:
            executor = dataclasses.replace(config.executor, scheduler=env_scheduler)
        except ValueError as exc:
            raise ConfigError("executor.scheduler", str(exc), f"${DASK_SCHEDULER_ENV}") from None
        config = dataclasses.replace(config, executor=executor)
        sources["executor.scheduler"] = f"${DASK_SCHEDULER_ENV}"
    for section in sections:
        for f in dataclasses.fields(hints[section]):
            sources.setdefault(f"{section}.{f.name}", "default")
    return LoadedConfig(config=config, sources=sources, path=None)


class ConfigFileError(ConfigError):
    """The configuration file as a whole cannot be used (unreadable, not UTF-8, not TOML): no key is at fault,
    so the message is ``<file>: <problem>`` (it read "config key '-'" before).

    Args:
        source: The file.
        problem: What is wrong with it.
    """

    def __init__(self, source: str | Path, problem: str) -> None:
        self.key = ""
        self.problem = problem
        self.source = str(source)
        LoopgapError.__init__(self, f"{self.source}: {problem}")


def load_config(path: str | Path | None = None) -> LoadedConfig:
    """Load ``loopgap.toml``.

    Args:
        path: The file. ``None`` uses ``./loopgap.toml`` if it exists, else the defaults.

    Returns:
        The effective configuration and the source of every value.

    Raises:
        ConfigFileError: The file is missing (when named), unreadable or not valid TOML.
        ConfigError: A bad key or value.
    """
    if path is None:
        candidate = Path(DEFAULT_CONFIG_FILE)
        if not candidate.is_file():
            return config_from_dict({}, "default")
        path = candidate
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise ConfigFileError(path, "file not found") from exc
    except IsADirectoryError as exc:
        raise ConfigFileError(path, "is a directory, not a file") from exc
    except OSError as exc:
        raise ConfigFileError(path, f"cannot read ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigFileError(path, f"not valid TOML: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at "
                              f"offset {exc.start})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigFileError(path, f"not valid TOML: {exc}") from exc
    loaded = config_from_dict(data, str(path))
    return dataclasses.replace(loaded, path=path)


def iter_effective(loaded: LoadedConfig) -> list[tuple[str, Any, str]]:
    """Every effective value as ``(dotted key, value, source)``, in declaration order."""
    rows = []
    for section in dataclasses.fields(AppConfig):
        obj = getattr(loaded.config, section.name)
        for f in dataclasses.fields(obj):
            key = f"{section.name}.{f.name}"
            rows.append((key, getattr(obj, f.name), loaded.sources.get(key, "default")))
    return rows
