"""The Extractor (`veriros extract`, SPEC §9): a Nav2 waypoint list + robot limits -> an admission request.

One job per leg (start -> waypoint 1, waypoint 1 -> waypoint 2, ...), with

* WCET  C_i = ceil_p(safety_factor * T(L_i)) + dwell_i, where L_i is the straight-line length of the leg and
  T the time of a trapezoidal velocity profile from rest to rest under `max_speed` v and `max_accel` a:
  T = L/v + v/a when L >= v^2/a (the robot reaches v), else T = 2 sqrt(L/a) (triangular profile).
  ceil_p rounds *up* to `places` decimals (default 3, i.e. milliseconds), exactly: the square roots are
  never rounded down, because the rounding is checked with rational arithmetic.
* release r_i = the waypoint's `release` (default 0) and deadline d_i = the waypoint's `deadline`, or the
  mission deadline (every leg, or with `split="proportional"` the mission deadline scaled by the leg's
  share of the cumulative WCET, rounded down). Deadlines must not decrease along the route: legs run in
  order, and with that (and releases 0) the gate's demand criterion is exactly the serial condition
  C_1 + ... + C_i <= d_i for every i.
* `wcet_method: "static"` and a PTA (below) whose hash the CA puts into `pta.hash`.

The straight line is the shortest path, so the safety factor must cover detours around obstacles (or give
a waypoint its planned `path_length`), turning in place and controller slack; it is required to be >= 1.

PTA document: the CA's derived PTA (`veriros.pta/v1`, app/certs/canonical.py: one location per leg with
release, wcet, deadline, `leg_done` edges, the property ids) plus a `route` member recording how every WCET
was derived, so the certificate's `pta.hash` binds the geometry and the limits, not only the job numbers::

    "route": {"format": "veriros.route/v1", "frame_id": "map", "profile": "trapezoidal",
              "limits": {"max_speed": "0.5", "max_accel": "0.5", "safety_factor": "1.5", "places": 3},
              "start": {"x": "0", "y": "0", "z": "0"},
              "legs": [{"job": "leg-1", "to": {"x": "4", "y": "0", "z": "0"}, "length_squared": "16",
                        "shape": "trapezoid", "dwell": "1", "motion": "9", "wcet": "10"}, ...]}

All numbers in the PTA are canonical decimal strings (SPEC §1), so its RFC 8785 hash is exact.

Input formats: YAML (the Nav2 rviz panel's `waypoints: {waypoint0: {pose: [x, y, z], orientation: [...]}}`,
or a `waypoints:`/`poses:` list of `{x, y}`, `[x, y]`, `{position: {...}}` or PoseStamped-like items, each
optionally with `id`, `dwell`, `deadline`, `release`, `path_length`; top-level `start`, `limits`,
`deadline`, `robot_id`, `mission_id`, `frame_id`), or a rosbag2 recording holding a FollowWaypoints or
NavigateThroughPoses goal (`..._Goal`, `..._SendGoal_Request` or a service event), its start pose from the
last `/amcl_pose` before the goal. The functions that compute are pure; reading files is at the edge.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from decimal import ROUND_CEILING, Context, Decimal, InvalidOperation
from fractions import Fraction
from pathlib import Path
from typing import Any

from app.errors import VerirosError
from app.numbers import NumberError, as_decimal

ROUTE_FORMAT = "veriros.route/v1"
_APPROX = Context(prec=60)


class ExtractError(VerirosError):
    """A waypoint file or limit the Extractor cannot use; `field` names the offending entry."""

    code = "invalid_mission_file"

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(f"{field}: {message}" if field else message, field=field)


# ---------------------------------------------------------------- values


def number(value: Any, where: str, *, positive: bool = False, nonnegative: bool = False) -> Decimal:
    """A finite decimal from YAML/JSON/CLI text (floats through their shortest repr); errors name `where`."""
    try:
        d = as_decimal(value.replace("_", "") if isinstance(value, str) else value)
    except NumberError as exc:
        raise ExtractError(str(exc), field=where) from None
    if not d.is_finite() or abs(d) >= Decimal(10) ** 12:
        raise ExtractError(f"{value} is not a finite number below 10^12", field=where)
    if positive and d <= 0:
        raise ExtractError(f"must be > 0 (got {d})", field=where)
    if nonnegative and d < 0:
        raise ExtractError(f"must be >= 0 (got {d})", field=where)
    return d


def text(d: Decimal) -> str:
    from app.numbers import canonical_text

    return canonical_text(d)


@dataclass(frozen=True)
class Pose:
    x: Decimal
    y: Decimal
    z: Decimal = Decimal(0)


@dataclass(frozen=True)
class Waypoint:
    pose: Pose
    id: str | None = None
    dwell: Decimal | None = None
    deadline: Decimal | None = None
    release: Decimal | None = None
    path_length: Decimal | None = None


@dataclass(frozen=True)
class Limits:
    max_speed: Decimal
    max_accel: Decimal
    safety_factor: Decimal = Decimal(1)
    dwell: Decimal = Decimal(0)

    @classmethod
    def checked(cls, max_speed: Any, max_accel: Any, safety_factor: Any = 1, dwell: Any = 0,
                where: str = "limits") -> Limits:
        sf = number(safety_factor, f"{where}.safety_factor", positive=True)
        if sf < 1:
            raise ExtractError(f"must be >= 1, or the WCETs are not conservative (got {sf})",
                               field=f"{where}.safety_factor")
        return cls(number(max_speed, f"{where}.max_speed", positive=True),
                   number(max_accel, f"{where}.max_accel", positive=True), sf,
                   number(dwell, f"{where}.dwell", nonnegative=True))


@dataclass(frozen=True)
class Route:
    """A parsed waypoint file: the poses and whatever settings the file itself carries."""

    waypoints: tuple[Waypoint, ...]
    start: Pose | None = None
    limits: Mapping[str, Any] | None = None
    deadline: Decimal | None = None
    robot_id: str | None = None
    mission_id: str | None = None
    frame_id: str | None = None


# ---------------------------------------------------------------- parsing (pure, over loaded data)


def parse_pose(obj: Any, where: str, *, position: bool = False) -> Pose:
    """`[x, y]`, `[x, y, yaw]`, `{x, y(, z)}`, `{position: ...}` or `{pose: ...}` (PoseStamped, Nav2 panel).

    A bare three-number waypoint list is `[x, y, yaw]`, as 2-D waypoint files write it (the heading does not
    change the straight-line length). Only under `pose:`/`position:` (the Nav2 rviz panel, PoseStamped) is a
    three-number list a position `[x, y, z]`.
    """
    if isinstance(obj, (list, tuple)):
        if len(obj) not in (2, 3):
            raise ExtractError(f"a pose list needs 2 or 3 numbers ([x, y], [x, y, yaw], or [x, y, z] under "
                               f"pose/position), got {len(obj)}", field=where)
        vals = [number(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return Pose(*vals) if position else Pose(vals[0], vals[1])
    if isinstance(obj, Mapping):
        if "pose" in obj:
            return parse_pose(obj["pose"], f"{where}.pose", position=True)
        if "position" in obj:
            return parse_pose(obj["position"], f"{where}.position", position=True)
        if "latitude" in obj or "longitude" in obj:
            raise ExtractError("a GPS waypoint (latitude/longitude) needs the route's GPS conversion; "
                               "give every waypoint latitude and longitude", field=where)
        for key in ("x", "y"):
            if key not in obj:
                raise ExtractError(f"missing {key!r} (a pose is {{x, y}}, [x, y], [x, y, yaw], has a position, "
                                   "or is a GPS waypoint with latitude and longitude)", field=where)
        return Pose(number(obj["x"], f"{where}.x"), number(obj["y"], f"{where}.y"),
                    number(obj.get("z", 0), f"{where}.z"))
    raise ExtractError(f"is not a pose (got {type(obj).__name__})", field=where)


# WGS 84 (the GPS datum): semi-major axis and first eccentricity squared.
_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def _geodetic(obj: Mapping[str, Any], where: str) -> tuple[float, float, float]:
    lat = float(number(obj.get("latitude"), f"{where}.latitude"))
    lon = float(number(obj.get("longitude"), f"{where}.longitude"))
    if not -90 <= lat <= 90:
        raise ExtractError(f"must be within [-90, 90] degrees (got {lat})", field=f"{where}.latitude")
    if not -180 <= lon <= 180:
        raise ExtractError(f"must be within [-180, 180] degrees (got {lon})", field=f"{where}.longitude")
    return lat, lon, float(number(obj.get("altitude", 0), f"{where}.altitude"))


def _ecef(lat: float, lon: float, alt: float) -> tuple[float, float, float]:
    phi, lam = math.radians(lat), math.radians(lon)
    n = _WGS84_A / math.sqrt(1 - _WGS84_E2 * math.sin(phi) ** 2)
    return ((n + alt) * math.cos(phi) * math.cos(lam), (n + alt) * math.cos(phi) * math.sin(lam),
            (n * (1 - _WGS84_E2) + alt) * math.sin(phi))


def gps_to_local(points: Sequence[tuple[float, float, float]],
                 origin: tuple[float, float, float]) -> list[Pose]:
    """GPS points as east/north/up metres in the local tangent plane at `origin` (WGS 84, ENU), to the mm.

    Floating point is used for the trigonometry; the results are rounded to whole millimetres, far below
    any GPS accuracy, and from there on everything is exact as for planar waypoints.
    """
    lat0, lon0 = math.radians(origin[0]), math.radians(origin[1])
    x0, y0, z0 = _ecef(*origin)
    out = []
    for p in points:
        x, y, z = _ecef(*p)
        dx, dy, dz = x - x0, y - y0, z - z0
        east = -math.sin(lon0) * dx + math.cos(lon0) * dy
        north = (-math.sin(lat0) * math.cos(lon0) * dx - math.sin(lat0) * math.sin(lon0) * dy
                 + math.cos(lat0) * dz)
        up = math.cos(lat0) * math.cos(lon0) * dx + math.cos(lat0) * math.sin(lon0) * dy + math.sin(lat0) * dz
        out.append(Pose(*(Decimal(round(v * 1000)).scaleb(-3) for v in (east, north, up))))
    return out


def _opt(obj: Mapping[str, Any], key: str, where: str, **kw: bool) -> Decimal | None:
    return None if obj.get(key) is None else number(obj[key], f"{where}.{key}", **kw)


def parse_waypoint(obj: Any, where: str) -> Waypoint:
    pose = parse_pose(obj, where)
    if not isinstance(obj, Mapping):
        return Waypoint(pose)
    ident = obj.get("id", obj.get("name"))
    if type(ident) is int:  # `id: 3` in a waypoint file is a name, not a quantity
        ident = str(ident)
    if ident is not None and (not isinstance(ident, str) or not ident or len(ident) > 128):
        raise ExtractError("must be a non-empty string of at most 128 characters", field=f"{where}.id")
    return Waypoint(pose, ident, _opt(obj, "dwell", where, nonnegative=True),
                    _opt(obj, "deadline", where, nonnegative=True), _opt(obj, "release", where, nonnegative=True),
                    _opt(obj, "path_length", where, nonnegative=True))


def _panel_order(key: str) -> tuple[int, str]:
    m = re.search(r"(\d+)$", key)
    return (int(m.group(1)) if m else sys.maxsize, key)


def _gps_items(items: list[tuple[str, Any]], doc: Mapping[str, Any]) -> tuple[list[tuple[str, Any]], Pose | None]:
    """GPS waypoints (every item has latitude/longitude) -> planar {x, y, z} items in the local tangent plane.

    The plane's origin is `gps_origin: {latitude, longitude(, altitude)}` when the file gives one, else the
    first waypoint; a `start` given in GPS is converted too (a planar `start` cannot be mixed with GPS).
    """
    items = [(where, {("latitude" if k == "lat" else "longitude" if k in ("lon", "lng") else k): x
                      for k, x in v.items()}) if isinstance(v, Mapping) and ("lat" in v or "lon" in v) else (where, v)
             for where, v in items]
    is_gps = [isinstance(v, Mapping) and ("latitude" in v or "longitude" in v) for _, v in items]
    if not any(is_gps):
        return items, None
    if not all(is_gps):
        where = items[is_gps.index(False)][0]
        raise ExtractError("mixes GPS (latitude/longitude) and planar waypoints; use one kind", field=where)
    points = [_geodetic(v, where) for where, v in items]
    origin_raw = doc.get("gps_origin")
    if origin_raw is not None and not isinstance(origin_raw, Mapping):
        raise ExtractError("must be a mapping with latitude and longitude", field="gps_origin")
    origin = _geodetic(origin_raw, "gps_origin") if origin_raw is not None else points[0]
    start_raw = doc.get("start")
    start: Pose | None = None
    if isinstance(start_raw, Mapping) and ("latitude" in start_raw or "longitude" in start_raw):
        start = gps_to_local([_geodetic(start_raw, "start")], origin)[0]
    elif start_raw is not None:
        raise ExtractError("a planar start cannot go with GPS waypoints; give it as latitude/longitude",
                           field="start")
    local = gps_to_local(points, origin)
    out = []
    for (where, v), pose in zip(items, local, strict=True):
        item = {k: val for k, val in v.items() if k not in ("latitude", "longitude", "altitude")}
        out.append((where, {**item, "x": pose.x, "y": pose.y, "z": pose.z}))
    return out, start


_PANEL_KEY = re.compile(r"^waypoint\d+$")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, Decimal, float)) and not isinstance(v, bool)


def _columns_or_pairs(raw: Any, key: str) -> Any:
    """`{x: [...], y: [...](, z: [...])}` columns and flat `[x1, y1, x2, y2, ...]` lists as waypoint lists."""
    if isinstance(raw, Mapping) and isinstance(raw.get("x"), list) and isinstance(raw.get("y"), list):
        cols = {c: raw[c] for c in ("x", "y", "z") if isinstance(raw.get(c), list)}
        if len({len(v) for v in cols.values()}) != 1:
            raise ExtractError(f"the coordinate lists {', '.join(sorted(cols))} differ in length", field=key)
        n = len(cols["x"])
        return [{c: cols[c][i] for c in cols} for i in range(n)]
    if isinstance(raw, list) and raw and all(_is_number(v) for v in raw):
        if len(raw) % 2:
            raise ExtractError(f"a flat list of numbers is read as x1, y1, x2, y2, ...; it has an odd length "
                               f"({len(raw)})", field=key)
        return [{"x": raw[i], "y": raw[i + 1]} for i in range(0, len(raw), 2)]
    return raw


def _named(name: str, value: Any) -> Any:
    """A named location (`kitchen: [x, y, yaw]` or `kitchen: {x, y}`) as a waypoint whose id is its name."""
    if isinstance(value, Mapping):
        return value if "id" in value else {"id": name, **value}
    if isinstance(value, (list, tuple)) and len(value) in (2, 3):
        return {"id": name, "x": value[0], "y": value[1]}  # [x, y, yaw]: the heading does not move the robot
    return value


def _waypoint_document(doc: Any, depth: int = 0) -> Any:
    """The mapping that holds `waypoints`/`poses`: the document itself, or inside `<node>: ros__parameters:`."""
    if not isinstance(doc, Mapping) or "waypoints" in doc or "poses" in doc or depth > 3:
        return doc
    if isinstance(doc.get("ros__parameters"), Mapping):
        return _waypoint_document(doc["ros__parameters"], depth + 1)
    nested = [v for v in doc.values() if isinstance(v, Mapping)
              and ("ros__parameters" in v or "waypoints" in v or "poses" in v)]
    if len(nested) == 1:
        return _waypoint_document(nested[0], depth + 1)
    return doc


def parse_route(doc: Any) -> Route:
    """A waypoint document (loaded YAML) -> Route; every error names the field."""
    if isinstance(doc, list):
        doc = {"waypoints": doc}
    doc = _waypoint_document(doc)
    if isinstance(doc, Mapping) and doc and "waypoints" not in doc and "poses" not in doc and all(
            (type(k) is int or (isinstance(k, str) and k.isdigit())) and isinstance(v, Mapping) for k, v in doc.items()):
        doc = {"waypoints": {str(k): v for k, v in doc.items()}}  # `1: {latitude, longitude}`, `2: ...`
    if not isinstance(doc, Mapping):
        raise ExtractError("the file must hold a mapping with `waypoints` (or a list of poses)", field="file")
    key = "waypoints" if "waypoints" in doc else "poses" if "poses" in doc else None
    if key is None:
        raise ExtractError("missing (no `waypoints` or `poses` list, at the top or under "
                           "`<node>: ros__parameters:`)", field="waypoints")
    raw = _columns_or_pairs(doc[key], key)
    items: list[tuple[str, Any]]
    if isinstance(raw, Mapping):
        if raw and all(_PANEL_KEY.match(str(k)) for k in raw):  # the Nav2 rviz panel: waypoint0, waypoint1, ...
            items = [(f"{key}.{k}", raw[k]) for k in sorted(raw, key=lambda k: _panel_order(str(k)))]
        else:  # named locations, in the order the file lists them; the name is the waypoint's id
            items = [(f"{key}.{k}", _named(str(k), v)) for k, v in raw.items()]
    elif isinstance(raw, list):
        items = [(f"{key}[{i}]", v) for i, v in enumerate(raw)]
    else:
        raise ExtractError("must be a list of poses (or the Nav2 panel's waypoint0.. mapping)", field=key)
    if not items:
        raise ExtractError("is empty: a mission needs at least one waypoint", field=key)
    items, start_override = _gps_items(items, doc)
    waypoints = tuple(parse_waypoint(v, where) for where, v in items)
    ids = [w.id for w in waypoints if w.id is not None]
    if len(ids) != len(set(ids)):
        raise ExtractError("waypoint ids must be unique", field=key)
    limits = doc.get("limits")
    if limits is not None and not isinstance(limits, Mapping):
        raise ExtractError("must be a mapping (max_speed, max_accel, dwell, safety_factor)", field="limits")
    for name in ("robot_id", "mission_id", "frame_id"):
        v = doc.get(name)
        if v is not None and (not isinstance(v, str) or not v):
            raise ExtractError("must be a non-empty string", field=name)
    start = start_override if start_override is not None else (
        parse_pose(doc["start"], "start") if doc.get("start") is not None else None)
    return Route(waypoints, start,
                 limits, None if doc.get("deadline") is None else number(doc["deadline"], "deadline", positive=True),
                 doc.get("robot_id"), doc.get("mission_id"), doc.get("frame_id"))


# ---------------------------------------------------------------- exact leg times


def _frac(d: Decimal) -> Fraction:
    return Fraction(d)


def _ceil_grid(approx: Decimal, ok: Any, places: int) -> Decimal:
    """The least multiple of 10^-places c >= 0 with ok(c), starting the search at `approx`."""
    ulp = Decimal(1).scaleb(-places)
    c = max(Decimal(0), approx.quantize(ulp, rounding=ROUND_CEILING))
    while not ok(_frac(c)):
        c += ulp
    while c > 0 and ok(_frac(c - ulp)):
        c -= ulp
    return c


def motion_bound(length_squared: Fraction, limits: Limits, places: int) -> tuple[Decimal, str]:
    """ceil_places(sf * T(L)) for L = sqrt(length_squared), exact; and the profile shape."""
    v, a, sf = _frac(limits.max_speed), _frac(limits.max_accel), _frac(limits.safety_factor)
    q = length_squared
    if q == 0:
        return Decimal(0), "none"
    length = Decimal(q.numerator, _APPROX).sqrt(_APPROX) / Decimal(q.denominator, _APPROX).sqrt(_APPROX)
    dv, da, dsf = (Decimal(v.numerator) / v.denominator, Decimal(a.numerator) / a.denominator,
                   Decimal(sf.numerator) / sf.denominator)
    if q >= (v * v / a) ** 2:  # reaches max_speed: T = L/v + v/a
        shift = sf * v / a

        def ok(c: Fraction) -> bool:
            rest = c - shift
            return rest >= 0 and rest * rest * v * v >= sf * sf * q
        approx = _APPROX.multiply(dsf, _APPROX.add(_APPROX.divide(length, dv), _APPROX.divide(dv, da)))
        return _ceil_grid(approx, ok, places), "trapezoid"

    def ok_tri(c: Fraction) -> bool:  # T = 2 sqrt(L / a)  <=>  c^4 a^2 >= 16 sf^4 q
        return c >= 0 and c ** 4 * a * a >= 16 * sf ** 4 * q
    approx = _APPROX.multiply(dsf, 2 * _APPROX.divide(length, da).sqrt(_APPROX))
    return _ceil_grid(approx, ok_tri, places), "triangle"


def _floor_places(x: Fraction, places: int) -> Decimal:
    scaled = math.floor(x * 10 ** places)
    return Decimal(scaled).scaleb(-places)


# ---------------------------------------------------------------- the request


@dataclass(frozen=True)
class Options:
    robot_id: str | None = None
    mission_id: str | None = None
    limits: Limits | None = None
    limit_overrides: Mapping[str, Any] | None = None
    deadline: Decimal | None = None
    deadlines: Sequence[Decimal] | None = None
    split: str = "mission"
    start: Pose | None = None
    places: int = 3
    config_sha256: str | None = None
    perception_bound: Decimal | None = None


def _limits(route: Route, opts: Options) -> Limits:
    if opts.limits is not None:
        return opts.limits
    merged: dict[str, Any] = dict(route.limits or {})
    merged.update({k: v for k, v in (opts.limit_overrides or {}).items() if v is not None})
    for name in ("max_speed", "max_accel"):
        if merged.get(name) is None:
            raise ExtractError(f"missing (give --{name.replace('_', '-')} or limits.{name} in the file)",
                               field=f"limits.{name}")
    return Limits.checked(merged["max_speed"], merged["max_accel"], merged.get("safety_factor", 1),
                          merged.get("dwell", 0))


def build_request(route: Route, opts: Options) -> dict[str, Any]:
    """The admission request for a route (pure): jobs, properties, wcet_method "static", the PTA."""
    from app.certs.canonical import derive_pta
    from app.gate.model import Job

    if not 0 <= opts.places <= 9:
        raise ExtractError("must be between 0 and 9", field="places")
    limits = _limits(route, opts)
    robot_id = opts.robot_id or route.robot_id
    if not robot_id:
        raise ExtractError("missing (give --robot-id or robot_id in the file)", field="robot_id")
    start = opts.start or route.start
    if start is None:
        raise ExtractError("missing: where does the first leg start? (give --start X,Y or `start` in the file)",
                           field="start")
    n = len(route.waypoints)
    mission_deadline = opts.deadline if opts.deadline is not None else route.deadline
    if opts.deadlines is not None and len(opts.deadlines) != n:
        raise ExtractError(f"{len(opts.deadlines)} deadlines for {n} waypoints", field="deadlines")
    if opts.split not in ("mission", "proportional"):
        raise ExtractError("must be 'mission' or 'proportional'", field="split")

    legs: list[dict[str, Any]] = []
    wcets: list[Decimal] = []
    prev = start
    for i, wp in enumerate(route.waypoints):
        where = f"waypoints[{i}]"
        if wp.path_length is not None:
            direct = (wp.pose.x - prev.x) ** 2 + (wp.pose.y - prev.y) ** 2 + (wp.pose.z - prev.z) ** 2
            if wp.path_length ** 2 < direct:
                raise ExtractError(f"{wp.path_length} is shorter than the straight line to the waypoint",
                                   field=f"{where}.path_length")
            q = _frac(wp.path_length) ** 2
        else:
            q = (_frac(wp.pose.x) - _frac(prev.x)) ** 2 + (_frac(wp.pose.y) - _frac(prev.y)) ** 2 + \
                (_frac(wp.pose.z) - _frac(prev.z)) ** 2
        motion, shape = motion_bound(q, limits, opts.places)
        dwell = wp.dwell if wp.dwell is not None else limits.dwell
        wcet = motion + dwell
        wcets.append(wcet)
        legs.append({"to": wp.pose, "q": q, "shape": shape, "dwell": dwell, "motion": motion, "wcet": wcet})
        prev = wp.pose

    total = sum((_frac(c) for c in wcets), Fraction(0))
    jobs: list[Job] = []
    cumulative = Fraction(0)
    for i, (wp, leg) in enumerate(zip(route.waypoints, legs, strict=True)):
        where = f"waypoints[{i}]"
        cumulative += _frac(leg["wcet"])
        own = opts.deadlines[i] if opts.deadlines is not None else wp.deadline
        if own is None:
            if mission_deadline is None:
                raise ExtractError("no deadline: give --deadline (mission), --deadlines, or a per-waypoint "
                                   "deadline", field=f"{where}.deadline")
            if opts.split == "proportional" and i < n - 1 and total > 0:
                own = _floor_places(_frac(mission_deadline) * cumulative / total, opts.places)
            else:
                own = mission_deadline
        elif mission_deadline is not None:
            own = min(own, mission_deadline)
        release = wp.release if wp.release is not None else Decimal(0)
        if own < release:
            raise ExtractError(f"deadline {text(own)} is before the release {text(release)}",
                               field=f"{where}.deadline")
        if jobs and own < jobs[-1].deadline:
            raise ExtractError(f"deadline {text(own)} is before the previous leg's {text(jobs[-1].deadline)}: "
                               "legs run in order, so deadlines must not decrease", field=f"{where}.deadline")
        jobs.append(Job(wp.id or f"leg-{i + 1}", release, leg["wcet"], own))
    if len({j.id for j in jobs}) != len(jobs):
        raise ExtractError("job ids must be unique (a waypoint id collides with a generated leg-N)", field="waypoints")

    properties: dict[str, Any] = {"timing": [{"id": "leg_deadlines"}]}
    if opts.perception_bound is not None:
        properties["probabilistic"] = [{"id": "perception_fail", "bound": opts.perception_bound}]
    pta = derive_pta(jobs, properties)

    def p3(p: Pose) -> dict[str, str]:
        return {"x": text(p.x), "y": text(p.y), "z": text(p.z)}

    pta["route"] = {
        "format": ROUTE_FORMAT, "frame_id": route.frame_id or "map", "profile": "trapezoidal",
        "limits": {"max_speed": text(limits.max_speed), "max_accel": text(limits.max_accel),
                   "safety_factor": text(limits.safety_factor), "places": opts.places},
        "start": p3(start),
        "legs": [{"job": j.id, "to": p3(leg["to"]), "length_squared": _fraction_text(leg["q"]),
                  "shape": leg["shape"], "dwell": text(leg["dwell"]), "motion": text(leg["motion"]),
                  "wcet": text(leg["wcet"])} for j, leg in zip(jobs, legs, strict=True)],
    }
    request: dict[str, Any] = {
        "mission_id": opts.mission_id or route.mission_id,
        "robot_id": robot_id,
        "jobs": [{"id": j.id, "release": j.release, "wcet": j.wcet, "deadline": j.deadline} for j in jobs],
        "properties": properties,
        "wcet_method": "static",
        "pta": pta,
    }
    if opts.config_sha256 is not None:
        request["bindings"] = {"config_sha256": opts.config_sha256, "event_map": {}}
    return request


def _fraction_text(f: Fraction) -> str:
    """Squared lengths of decimal coordinates are decimals (the denominator divides a power of ten): exactly.

    Dividing Decimals would round at the context's 28 digits, which long float32-derived coordinates exceed.
    """
    k, den = 0, f.denominator
    while den % 10 == 0:
        den //= 10
        k += 1
    while den % 2 == 0 or den % 5 == 0:
        den = den // 2 if den % 2 == 0 else den // 5
        k += 1
    if den != 1:
        raise ExtractError(f"internal: {f} is not a decimal", field="length_squared")
    return text(Decimal(f.numerator * 10**k // f.denominator).scaleb(-k))


# ---------------------------------------------------------------- files (the edge)


def _yaml_loader() -> Any:
    import yaml

    class DecimalLoader(yaml.SafeLoader):
        """YAML floats as exact Decimals of the text written, not binary floats."""

    def decimal_float(loader: Any, node: Any) -> Any:
        raw = str(loader.construct_scalar(node)).replace("_", "")
        try:
            return Decimal(raw)
        except InvalidOperation:
            return raw  # .inf / .nan: refused later with the field's name

    DecimalLoader.add_constructor("tag:yaml.org,2002:float", decimal_float)
    return DecimalLoader


def load_yaml_route(path: Path) -> Route:
    import yaml

    try:
        doc = yaml.load(path.read_text(encoding="utf-8"), Loader=_yaml_loader())
    except OSError as exc:
        raise ExtractError(f"cannot read {path}: {exc.strerror}", field="file") from None
    except yaml.YAMLError as exc:
        raise ExtractError(f"{path} is not valid YAML: {exc}", field="file") from None
    return parse_route(doc)


_GOAL_TYPE = re.compile(r"(FollowWaypoints|NavigateThroughPoses)_(Goal|SendGoal_Request|SendGoal_Event)$")


def _find_poses(msg: Any, depth: int = 0) -> list[Any] | None:
    """The first list of PoseStamped-like items (having .pose.position) in a goal message, searched by field."""
    if depth > 4:
        return None
    fields = getattr(msg, "__dataclass_fields__", None) or {}
    for name in fields:
        v = getattr(msg, name)
        if isinstance(v, (list, tuple)):
            if v and all(hasattr(getattr(p, "pose", None), "position") for p in v):
                return list(v)
            for item in v:
                found = _find_poses(item, depth + 1)
                if found:
                    return found
        elif hasattr(v, "__dataclass_fields__"):
            found = _find_poses(v, depth + 1)
            if found:
                return found
    return None


def load_bag_route(path: Path, *, goal_index: int = 0, pose_topic: str = "/amcl_pose") -> Route:
    """A FollowWaypoints / NavigateThroughPoses goal recorded in a rosbag2 recording (.db3 or .mcap)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several unrelated error types
        raise ExtractError(f"cannot read recording {path}: {exc}", field="file") from None
    try:
        goal_conns = [c for c in reader.connections if _GOAL_TYPE.search(c.msgtype)]
        if not goal_conns:
            raise ExtractError("the recording holds no FollowWaypoints or NavigateThroughPoses goal "
                               f"(topics: {', '.join(sorted({c.topic for c in reader.connections})) or 'none'})",
                               field="goal")
        goals = [(ts, conn, raw) for conn, ts, raw in reader.messages(connections=goal_conns)]
        if not goals:
            raise ExtractError("the goal topics hold no messages", field="goal")
        if not 0 <= goal_index < len(goals):
            raise ExtractError(f"index {goal_index} out of range: the recording holds {len(goals)} goal(s)",
                               field="goal")
        ts, conn, raw = goals[goal_index]
        poses = _find_poses(reader.deserialize(raw, conn.msgtype))
        if not poses:
            raise ExtractError(f"the {conn.msgtype} message on {conn.topic} holds no poses", field="goal.poses")
        waypoints = tuple(Waypoint(_msg_pose(p.pose.position, f"goal.poses[{i}].pose.position"))
                          for i, p in enumerate(poses))
        start = None
        pose_conns = [c for c in reader.connections if c.topic == pose_topic]
        if pose_conns:
            for c, _pts, praw in reader.messages(connections=pose_conns, stop=ts + 1):
                m = reader.deserialize(praw, c.msgtype)
                inner: Any = getattr(m, "pose", None)
                inner = getattr(inner, "pose", inner)  # PoseWithCovarianceStamped.pose.pose or PoseStamped.pose
                start = _msg_pose(inner.position, f"{pose_topic}.pose.position")
        frame = getattr(getattr(poses[0], "header", None), "frame_id", None) or None
        return Route(waypoints, start=start, frame_id=frame)
    finally:
        reader.close()


def _msg_pose(position: Any, where: str) -> Pose:
    return Pose(number(float(position.x), f"{where}.x"), number(float(position.y), f"{where}.y"),
                number(float(position.z), f"{where}.z"))


def load_route(path: Path, *, goal_index: int = 0, pose_topic: str = "/amcl_pose") -> Route:
    """YAML waypoint file, or a rosbag2 recording (a directory, .db3 or .mcap) with a recorded goal."""
    if not path.exists():
        raise ExtractError(f"{path} does not exist", field="file")
    if path.is_dir() or path.suffix in (".db3", ".mcap"):
        return load_bag_route(path, goal_index=goal_index, pose_topic=pose_topic)
    return load_yaml_route(path)


# ---------------------------------------------------------------- CLI (`veriros extract`)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `veriros extract` options (app/cli.py adds the subparser and --data-dir)."""
    p.add_argument("file", help="Nav2 waypoint YAML, or a rosbag2 recording with a FollowWaypoints/"
                                "NavigateThroughPoses goal")
    p.add_argument("--robot-id", help="the robot (else robot_id in the file)")
    p.add_argument("--mission-id", help="mission id (else mission_id in the file)")
    p.add_argument("--max-speed", help="m/s (else limits.max_speed)")
    p.add_argument("--max-accel", help="m/s^2 (else limits.max_accel)")
    p.add_argument("--dwell", help="seconds at each waypoint (default 0; a waypoint's own dwell wins)")
    p.add_argument("--safety-factor", help="multiplies the motion time, >= 1 (default 1)")
    p.add_argument("--deadline", help="mission deadline, seconds from mission start")
    p.add_argument("--deadlines", help="per-waypoint deadlines, comma-separated")
    p.add_argument("--split", choices=["mission", "proportional"], default="mission",
                   help="with only a mission deadline: every leg due at it (default), or due at its share")
    p.add_argument("--start", help="start pose X,Y[,Z] (else `start` in the file, or the bag's --pose-topic)")
    p.add_argument("--places", type=int, default=3, help="decimal places WCETs are rounded up to (default 3)")
    p.add_argument("--goal-index", type=int, default=0, help="which recorded goal (default 0, the first)")
    p.add_argument("--pose-topic", default="/amcl_pose", help="start pose topic in a bag (default /amcl_pose)")
    p.add_argument("--perception-bound", help="add probabilistic property perception_fail with this bound")
    p.add_argument("--config", action="append", metavar="FILE",
                   help="bind the config hash of this launch/parameter file or directory (repeat for each)")
    p.add_argument("--out", help="write the request here (default: stdout)")


def options_from_args(args: argparse.Namespace) -> Options:
    start = None
    if args.start:
        parts = args.start.split(",")
        start = parse_pose([number(v, f"--start[{i}]") for i, v in enumerate(parts)], "--start")
    deadlines = None
    if args.deadlines:
        deadlines = [number(v, f"--deadlines[{i}]", nonnegative=True) for i, v in enumerate(args.deadlines.split(","))]
    config = None
    if args.config:
        from veriros_bridge.confighash import config_sha256

        try:
            config = config_sha256(args.config)
        except VerirosError as exc:
            raise ExtractError(exc.message, field="--config") from None
    overrides = {"max_speed": args.max_speed, "max_accel": args.max_accel, "dwell": args.dwell,
                 "safety_factor": args.safety_factor}
    return Options(robot_id=args.robot_id, mission_id=args.mission_id, limit_overrides=overrides,
                   deadline=None if args.deadline is None else number(args.deadline, "--deadline", positive=True),
                   deadlines=deadlines, split=args.split, start=start, places=args.places, config_sha256=config,
                   perception_bound=None if args.perception_bound is None
                   else number(args.perception_bound, "--perception-bound", positive=True))


def cmd_extract(args: argparse.Namespace) -> int:
    """`veriros extract`: print (or write) the admission request; exit 1 naming the bad field."""
    from app import jsonio

    try:
        path = Path(args.file)
        route = load_route(path, goal_index=args.goal_index, pose_topic=args.pose_topic)
        opts = options_from_args(args)
        if opts.mission_id is None and route.mission_id is None:
            opts = Options(**{**opts.__dict__, "mission_id": path.stem})
        request = build_request(route, opts)
    except VerirosError as exc:
        print(f"veriros extract: {exc.message}", file=sys.stderr)
        return 1
    out = jsonio.dumps(request) + "\n"
    if args.out:
        Path(args.out).write_text(out)
        jobs = request["jobs"]
        print(f"{len(jobs)} legs, total WCET {text(sum((j['wcet'] for j in jobs), Decimal(0)))} s, written to "
              f"{args.out}", file=sys.stderr)
    else:
        sys.stdout.write(out)
    return 0
