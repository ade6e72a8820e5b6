"""The episode-log contract: topics, message schemas, versions, conventions.

One MCAP file holds one episode (one detector x route x repetition). Every message is JSON (message encoding
``json``), described by a JSON Schema registered with schema encoding ``jsonschema`` and named
``loopgap.<Name>``; the schema's ``version`` keyword is the contract version of that message type. Box lists are
*columnar inside a message*: ``{"x_m": [...], "y_m": [...], ...}``, one list per field, all of equal length, so
that a reader decodes straight into arrays.

Conventions, stated once here, in the table of value checks (:data:`CHECKS`, :data:`ALLOWED`) that the
writer, ``loopgap validate`` (:func:`loopgap.logs.validate.check_messages`) and ingest all apply:

* Boxes, velocities and waypoints are in the **ego (LiDAR) frame of their frame**: x forward, y left, z up.
  A box is given by its centre (``x_m, y_m, z_m``), its size (``length_m`` along the heading, ``width_m``,
  ``height_m``; all > 0) and ``yaw_rad``, counter-clockwise from +x, in (-pi, pi].
* Velocities are over ground, expressed in ego axes (``vx_mps, vy_mps``).
* The ego pose (``/ego/state``) and the route (``/route``) are in the **world frame** (x, y in metres, yaw
  counter-clockwise from +x).
* Units are SI and appear in field names. ``timestamp_ns`` equals the MCAP ``log_time`` of the message.
* ``frame_idx`` starts at 0 and strictly increases on every per-frame topic.
* Classes are ``car`` and ``pedestrian`` (CARLA's ``vehicle`` and ``walker``; see :data:`CARLA_CLASS_MAP`).

The episode identity lives in one MCAP Metadata record named :data:`METADATA_NAME`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np

from loopgap import routes

#: Version of the contract as a whole; written into the metadata record and the MCAP header library string.
CONTRACT_VERSION: Final = 1
#: MCAP header ``library`` string. Fixed (no package version) so that the writer's output is reproducible.
LIBRARY: Final = f"loopgap-logs/{CONTRACT_VERSION}"
#: MCAP header ``profile``: empty, since JSON messages need no profile.
PROFILE: Final = ""
SCHEMA_ENCODING: Final = "jsonschema"
MESSAGE_ENCODING: Final = "json"
#: Name of the MCAP Metadata record with the episode identity.
METADATA_NAME: Final = "loopgap.episode"

#: Object classes the contract knows.
CLASSES: Final = ("car", "pedestrian")
#: CARLA blueprint families mapped onto :data:`CLASSES`.
CARLA_CLASS_MAP: Final = {"vehicle": "car", "walker": "pedestrian"}

#: Event types on ``/events``; the collision types and their leaderboard-1.0 penalty multipliers.
EVENT_TYPES: Final = (
    "collision_vehicle",
    "collision_pedestrian",
    "collision_static",
    "red_light",
    "stop_sign",
    "outside_route_lanes",
    "route_deviation",
    "blocked",
    "timeout",
    "route_completed",
)
#: Status strings of ``/episode/outcome``, as the CARLA leaderboard 1.0 writes them.
STATUSES: Final = (
    "Completed",
    "Failed - Agent got blocked",
    "Failed - Agent timed out",
    "Failed - Agent deviated from the route",
    "Failed - Simulation crashed",
    "Failed - Agent crashed",
)

DType = Literal["int", "float", "str", "bool"]
Check = Literal["", "positive", "nonneg", "unit", "signed_unit", "angle", "class", "event", "status", "percent",
                "route_id"]

#: How far past pi a yaw may be: (-pi, pi] has to survive the float round trip of a wrapped angle.
ANGLE_TOLERANCE_RAD: Final = 1e-9


@dataclass(frozen=True)
class ValueCheck:
    """A constraint on a numeric field's values, ``lo <= value <= hi`` (``lo < value`` when ``lo_open``): the
    one table of the writer, the validator and ingest. Bounds rather than predicates, so that a consumer can
    compile a topic's checks once into bound vectors and test a frame's array in one pass (the writer does).

    Attributes:
        problem: How a violation reads (``must be > 0``).
        lo: Lower bound.
        hi: Upper bound (``inf`` for none).
        lo_open: The lower bound itself is not allowed.
    """

    problem: str
    lo: float
    hi: float = math.inf
    lo_open: bool = False

    def violates(self, a: np.ndarray) -> np.ndarray:
        """(N,) -> (N,) bool, True where a value breaks the constraint; NaN (a null) never does."""
        bad = a <= self.lo if self.lo_open else a < self.lo
        return bad if self.hi == math.inf else bad | (a > self.hi)

    def holds(self, x: float) -> bool:
        """Whether a finite scalar meets the constraint."""
        return (self.lo < x if self.lo_open else self.lo <= x) and x <= self.hi


#: The numeric checks, by the :attr:`FieldSpec.check` that names them.
CHECKS: Final[dict[str, ValueCheck]] = {
    "positive": ValueCheck("must be > 0", 0.0, lo_open=True),
    "nonneg": ValueCheck("must be >= 0", 0.0),
    "unit": ValueCheck("must be in [0, 1]", 0.0, 1.0),
    "signed_unit": ValueCheck("must be in [-1, 1]", -1.0, 1.0),
    "percent": ValueCheck("must be in [0, 100]", 0.0, 100.0),
    "angle": ValueCheck("must be in (-pi, pi]", -(math.pi + ANGLE_TOLERANCE_RAD), math.pi + ANGLE_TOLERANCE_RAD),
}
#: The string checks: the values each allows.
ALLOWED: Final[dict[str, tuple[str, ...]]] = {"class": CLASSES, "event": EVENT_TYPES, "status": STATUSES}


def unknown_value(check: str, value: object) -> str:
    """How a string outside :data:`ALLOWED` ``[check]`` reads."""
    return f"unknown value {value!r} (known: {', '.join(ALLOWED[check])})"


@dataclass(frozen=True)
class FieldSpec:
    """One field of a message.

    Attributes:
        name: JSON key; its unit suffix matches ``unit``.
        dtype: JSON type of the value (or of each element for a column).
        unit: SI unit (``m``, ``rad``, ``m/s``, ``ns``, ``s``, ``1`` for dimensionless, ``""`` for none).
        frame: ``ego``, ``world`` or ``""``.
        doc: One line of description.
        column: True for a per-box list, False for a per-message scalar.
        nullable: ``null`` (unknown) is allowed; only velocity estimates of detections may be unknown.
        check: Extra constraint on finite values: a key of :data:`CHECKS` or :data:`ALLOWED`.
    """

    name: str
    dtype: DType
    unit: str
    frame: str
    doc: str
    column: bool = False
    nullable: bool = False
    check: Check = ""


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the contract.

    Attributes:
        topic: MCAP channel topic.
        schema_name: ``loopgap.<Name>``.
        version: Schema version this code writes and reads.
        per: How often it is written: ``frame``, ``episode``, ``event``, ``end`` or ``frame (optional)``.
        required: A log without it fails validation.
        doc: One line of description.
        fields: The fields, in the order they are written.
        heavy: Large sensor data, kept in chunks of its own so that box readers never decompress it.
    """

    topic: str
    schema_name: str
    version: int
    per: str
    required: bool
    doc: str
    fields: tuple[FieldSpec, ...]
    heavy: bool = False

    @property
    def columns(self) -> tuple[FieldSpec, ...]:
        """The per-box list fields."""
        return tuple(f for f in self.fields if f.column)

    @property
    def scalars(self) -> tuple[FieldSpec, ...]:
        """The per-message scalar fields."""
        return tuple(f for f in self.fields if not f.column)

    @property
    def per_frame(self) -> bool:
        """Whether ``frame_idx`` must strictly increase from message to message."""
        return self.per.startswith("frame")


def _header() -> tuple[FieldSpec, ...]:
    return (
        FieldSpec("frame_idx", "int", "1", "", "Frame index, from 0, strictly increasing per topic.", check="nonneg"),
        FieldSpec("timestamp_ns", "int", "ns", "", "Simulation time of the frame; equals the MCAP log_time.",
                  check="nonneg"),
    )


def _box(nullable_velocity: bool) -> tuple[FieldSpec, ...]:
    return (
        FieldSpec("class", "str", "", "", "Object class, one of CLASSES.", column=True, check="class"),
        FieldSpec("x_m", "float", "m", "ego", "Box centre, forward.", column=True),
        FieldSpec("y_m", "float", "m", "ego", "Box centre, left.", column=True),
        FieldSpec("z_m", "float", "m", "ego", "Box centre, up.", column=True),
        FieldSpec("length_m", "float", "m", "ego", "Extent along the heading.", column=True, check="positive"),
        FieldSpec("width_m", "float", "m", "ego", "Extent across the heading.", column=True, check="positive"),
        FieldSpec("height_m", "float", "m", "ego", "Vertical extent.", column=True, check="positive"),
        FieldSpec("yaw_rad", "float", "rad", "ego", "Heading, counter-clockwise from +x, in (-pi, pi].",
                  column=True, check="angle"),
        FieldSpec("vx_mps", "float", "m/s", "ego", "Velocity over ground, forward component.", column=True,
                  nullable=nullable_velocity),
        FieldSpec("vy_mps", "float", "m/s", "ego", "Velocity over ground, left component.", column=True,
                  nullable=nullable_velocity),
    )


EGO_STATE = TopicSpec(
    "/ego/state", "loopgap.EgoState", 1, "frame", True, "Ego pose in the world frame, speed and control.",
    _header() + (
        FieldSpec("x_m", "float", "m", "world", "Ego position (rear-axle centre), world x."),
        FieldSpec("y_m", "float", "m", "world", "Ego position, world y."),
        FieldSpec("yaw_rad", "float", "rad", "world", "Ego heading, counter-clockwise from world +x.", check="angle"),
        FieldSpec("speed_mps", "float", "m/s", "", "Ego speed over ground.", check="nonneg"),
        FieldSpec("steer", "float", "1", "", "Steering command in [-1, 1], positive to the left.",
                  check="signed_unit"),
        FieldSpec("throttle", "float", "1", "", "Throttle command in [0, 1].", check="unit"),
        FieldSpec("brake", "float", "1", "", "Brake command in [0, 1].", check="unit"),
    ),
)

ROUTE = TopicSpec(
    "/route", "loopgap.Route", 1, "episode", True, "Route polyline in the world frame with target speeds.",
    _header() + (
        FieldSpec("route_id", "str", "", "", "Route id (RouteScenario_12, route_000, ...); a route index, an integer "
                  ">= 0 as older logs hold, reads as RouteScenario_<index> (docs/log-format.md, Route ids).",
                  check="route_id"),
        FieldSpec("town", "str", "", "", "Town (map) name."),
        FieldSpec("length_m", "float", "m", "", "Route length along the polyline.", check="positive"),
        FieldSpec("x_m", "float", "m", "world", "Polyline vertex, world x.", column=True),
        FieldSpec("y_m", "float", "m", "world", "Polyline vertex, world y.", column=True),
        FieldSpec("target_speed_mps", "float", "m/s", "", "Speed limit from this vertex on.", column=True,
                  check="nonneg"),
    ),
)

GROUND_TRUTH = TopicSpec(
    "/ground_truth/objects", "loopgap.Objects", 1, "frame", True, "Ground-truth objects around the ego.",
    _header() + (FieldSpec("id", "int", "1", "", "Actor id, stable over the episode.", column=True,
                           check="nonneg"),) + _box(nullable_velocity=False),
)

DETECTIONS = TopicSpec(
    "/perception/detections", "loopgap.Detections", 1, "frame", True,
    "Detector output after score threshold and NMS, with scores; velocity may be unknown (null).",
    _header() + _box(nullable_velocity=True)
    + (FieldSpec("score", "float", "1", "", "Confidence in [0, 1].", column=True, check="unit"),),
)

TRACKS = TopicSpec(
    "/perception/tracks", "loopgap.Tracks", 1, "frame", False,
    "Tracks the planner saw (after the consecutive-hits rule), with tracker velocities.",
    _header() + (
        FieldSpec("track_id", "int", "1", "", "Track id, stable while the track lives.", column=True,
                  check="nonneg"),
    ) + _box(nullable_velocity=False) + (
        FieldSpec("age", "int", "1", "", "Frames since the track was born.", column=True, check="nonneg"),
        FieldSpec("hits", "int", "1", "", "Consecutive frames with a matched detection.", column=True,
                  check="nonneg"),
    ),
)


def _waypoints(topic: str, doc: str) -> TopicSpec:
    return TopicSpec(
        topic, "loopgap.Waypoints", 1, "frame", False, doc,
        _header() + (
            FieldSpec("dt_s", "float", "s", "", "Time between waypoints (PlanT: 0.5 s).", check="positive"),
            FieldSpec("x_m", "float", "m", "ego", "Waypoint, forward.", column=True),
            FieldSpec("y_m", "float", "m", "ego", "Waypoint, left.", column=True),
        ),
    )


WAYPOINTS = _waypoints("/planner/waypoints", "Planner output given perception (drives the ego).")
WAYPOINTS_GT = _waypoints("/planner/waypoints_gt", "Planner output given ground truth (logged only).")

EVENTS = TopicSpec(
    "/events", "loopgap.Event", 1, "event", False, "Infractions and terminations, as they happen.",
    _header() + (
        FieldSpec("type", "str", "", "", "One of EVENT_TYPES.", check="event"),
        FieldSpec("actor_id", "int", "1", "", "Other actor's id for collisions, -1 otherwise."),
        FieldSpec("x_m", "float", "m", "world", "Where it happened, world x."),
        FieldSpec("y_m", "float", "m", "world", "Where it happened, world y."),
        FieldSpec("penalty", "float", "1", "", "Multiplier applied to the infraction penalty (1 = none).",
                  check="unit"),
        FieldSpec("description", "str", "", "", "Human-readable message."),
    ),
)

OUTCOME = TopicSpec(
    "/episode/outcome", "loopgap.Outcome", 1, "end", True,
    "Driving outcome by the CARLA leaderboard 1.0 rules, written once at the end.",
    _header() + (
        FieldSpec("status", "str", "", "", "Leaderboard status string, one of STATUSES.", check="status"),
        FieldSpec("driving_score", "float", "1", "", "route_completion x infraction_penalty, in [0, 100].",
                  check="percent"),
        FieldSpec("route_completion", "float", "1", "", "Percentage of the route completed, [0, 100].",
                  check="percent"),
        FieldSpec("infraction_penalty", "float", "1", "", "Product of the penalty multipliers, [0, 1].",
                  check="unit"),
        FieldSpec("collisions_vehicle", "int", "1", "", "Collisions with vehicles.", check="nonneg"),
        FieldSpec("collisions_pedestrian", "int", "1", "", "Collisions with pedestrians.", check="nonneg"),
        FieldSpec("collisions_static", "int", "1", "", "Collisions with static objects (layout).", check="nonneg"),
        FieldSpec("red_light", "int", "1", "", "Red-light infractions.", check="nonneg"),
        FieldSpec("stop_sign", "int", "1", "", "Stop-sign infractions.", check="nonneg"),
        FieldSpec("route_deviation", "int", "1", "", "Route deviations (terminating).", check="nonneg"),
        FieldSpec("blocked", "int", "1", "", "Agent blocked (terminating).", check="nonneg"),
        FieldSpec("timeout", "int", "1", "", "Route timeout (terminating).", check="nonneg"),
        FieldSpec("route_length_m", "float", "m", "", "Route length.", check="positive"),
        FieldSpec("duration_s", "float", "s", "", "Simulated time of the episode.", check="nonneg"),
    ),
)

LIDAR = TopicSpec(
    "/lidar/points", "loopgap.PointCloud", 1, "frame (optional)", False,
    "Optional point cloud in the ego frame; base64 of little-endian float32 x, y, z, intensity.",
    _header() + (
        FieldSpec("num_points", "int", "1", "", "Number of points.", check="nonneg"),
        FieldSpec("point_format", "str", "", "", "Always 'xyzi-f32le'."),
        FieldSpec("data", "str", "", "ego", "base64 of num_points x 4 float32 (x, y, z in m; intensity)."),
    ),
    heavy=True,
)

#: Every topic of the contract, in the order ``docs/log-format.md`` lists them.
TOPICS: Final[tuple[TopicSpec, ...]] = (
    EGO_STATE, ROUTE, GROUND_TRUTH, DETECTIONS, TRACKS, WAYPOINTS, WAYPOINTS_GT, EVENTS, OUTCOME, LIDAR,
)
TOPICS_BY_NAME: Final = {t.topic: t for t in TOPICS}
#: Supported versions per schema name (a reader refuses others).
SCHEMA_VERSIONS: Final = {t.schema_name: (t.version,) for t in TOPICS}
#: Topics a valid log must contain.
REQUIRED_TOPICS: Final = tuple(t.topic for t in TOPICS if t.required)
#: The Foxglove visualisation topic written by ``loopgap simulate --foxglove`` (JSON ``foxglove.SceneUpdate``).
FOXGLOVE_TOPIC: Final = "/foxglove/scene"
#: The point format of :data:`LIDAR`.
POINT_FORMAT: Final = "xyzi-f32le"


@dataclass(frozen=True)
class EpisodeMeta:
    """Episode identity, written as the MCAP Metadata record :data:`METADATA_NAME` (all values strings).

    Attributes:
        model: Detector profile name, ``<architecture>@<checkpoint>`` (e.g. ``pointpillars@36h``).
        route_id: Route id (:func:`loopgap.routes.route_id`: a route index given here, 3 or "3", is kept as
            ``RouteScenario_3``).
        town: Town (map) name.
        repetition: Repetition index of this (model, route).
        hz: Frame rate in Hz.
        detector: Detector (architecture) name.
        planner: Planner name.
        source: Who wrote the log (``loopgap-sim``, ``carla``).
        seed: Scenario seed (-1 if not applicable).
    """

    model: str
    route_id: str
    town: str
    repetition: int = 0
    hz: float = 10.0
    detector: str = ""
    planner: str = "loopgap-rule"
    source: str = "loopgap-sim"
    seed: int = -1

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "route_id", routes.route_id(self.route_id))
        except routes.RouteIdError as exc:
            raise ValueError(f"'route_id' = {self.route_id!r} ({exc})") from None

    def to_metadata(self) -> dict[str, str]:
        """The metadata record's string map."""
        return {
            "contract_version": str(CONTRACT_VERSION),
            "model": self.model,
            "route_id": str(self.route_id),
            "town": self.town,
            "repetition": str(self.repetition),
            "hz": repr(float(self.hz)),
            "detector": self.detector,
            "planner": self.planner,
            "source": self.source,
            "seed": str(self.seed),
        }

    @classmethod
    def from_metadata(cls, data: dict[str, str]) -> EpisodeMeta:
        """Parse a metadata record's map.

        Raises:
            KeyError: A required key is missing.
            ValueError: A value does not parse, or is out of its range (a route or repetition below 0, a
                frame rate that is not a finite number > 0); the message names the key and its value.
        """
        hz = data["hz"]
        try:
            rate = float(hz)
        except ValueError:
            rate = math.nan
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"'hz' = {hz!r} (must be a finite number > 0)")
        return cls(
            model=data["model"],
            route_id=data["route_id"],
            town=data.get("town", ""),
            repetition=_metadata_int(data, "repetition", "0", 0),
            hz=rate,
            detector=data.get("detector", ""),
            planner=data.get("planner", ""),
            source=data.get("source", ""),
            seed=_metadata_int(data, "seed", "-1", None),
        )


def _metadata_int(data: dict[str, str], key: str, default: str | None, minimum: int | None) -> int:
    """An integer of the metadata record; ``default`` None makes the key required."""
    raw = data[key] if default is None else data.get(key, default)
    try:
        value = int(raw)
    except ValueError:
        value = None
    if value is None or (minimum is not None and value < minimum):
        want = "an integer" + (f" >= {minimum}" if minimum is not None else "")
        raise ValueError(f"{key!r} = {raw!r} (must be {want})")
    return value


def contract_version_of(data: dict[str, str]) -> int:
    """The ``contract_version`` of a metadata record's map (this version when the key is absent).

    Raises:
        ValueError: Not an integer >= 1 (the message names the key and its value).
    """
    return _metadata_int(data, "contract_version", str(CONTRACT_VERSION), 1)


_JSON_TYPES: Final = {"int": "integer", "float": "number", "str": "string", "bool": "boolean"}


def json_schema(spec: TopicSpec) -> dict[str, object]:
    """The JSON Schema registered for a topic (draft 2020-12, with a ``version`` keyword)."""
    props: dict[str, object] = {}
    for f in spec.fields:
        # A route id may be an older log's integer index (loopgap.routes).
        types = [_JSON_TYPES[f.dtype], *(["integer"] if f.check == "route_id" else []),
                 *(["null"] if f.nullable else [])]
        item: dict[str, object] = {"type": types[0] if len(types) == 1 else types}
        desc = f.doc + (f" Unit: {f.unit}." if f.unit not in ("", "1") else "") + (
            f" Frame: {f.frame}." if f.frame else "")
        if f.column:
            props[f.name] = {"type": "array", "items": item, "description": desc}
        else:
            props[f.name] = {**item, "description": desc}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": spec.schema_name,
        "version": spec.version,
        "description": spec.doc,
        "type": "object",
        "properties": props,
        "required": [f.name for f in spec.fields],
    }
