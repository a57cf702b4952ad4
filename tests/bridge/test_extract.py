"""`veriros extract`: leg times checked by hand, the accepted file formats, and errors that name the field."""

from __future__ import annotations

import json
import math
from decimal import Decimal
from fractions import Fraction
from pathlib import Path
from typing import Any

import pytest
from veriros_bridge.synth import BagWriter, default_message, register_msg, typestore_humble

from app.certs.canonical import pta_hash
from app.cli import main as veriros_main
from app.extract import ExtractError, Limits, Options, Pose, build_request, load_route, motion_bound, parse_route

D = Decimal


def request(doc: Any, **opts: Any) -> dict[str, Any]:
    return build_request(parse_route(doc), Options(**opts))


ROUTE = {"robot_id": "amr-07", "start": {"x": 0, "y": 0},
         "limits": {"max_speed": D("1"), "max_accel": D("0.5"), "safety_factor": D("1.5"), "dwell": D("1")},
         "waypoints": [{"x": 4, "y": 0}, {"pose": {"position": {"x": 4, "y": 3}}}, {"pose": [4, D("3.1"), 0]}]}


def test_leg_wcets_match_hand_computed_trapezoidal_times() -> None:
    # v = 1 m/s, a = 0.5 m/s^2: the robot reaches v after v^2/a = 2 m (accelerating and braking).
    # leg 1: 4 m   -> T = 4/1 + 1/0.5 = 6 s   -> 1.5 * 6 = 9 s   + dwell 1 = 10 s
    # leg 2: 3 m   -> T = 3 + 2 = 5 s         -> 7.5 s           + 1       = 8.5 s
    # leg 3: 0.1 m -> triangular, T = 2 sqrt(0.1 / 0.5) = 0.8944271909... -> 1.5 T = 1.3416407864...
    #                 rounded up to ms: 1.342 s + 1 = 2.342 s
    req = request(ROUTE, deadline=D(30))
    assert [(j["id"], j["release"], j["wcet"], j["deadline"]) for j in req["jobs"]] == [
        ("leg-1", 0, D("10"), D(30)), ("leg-2", 0, D("8.5"), D(30)), ("leg-3", 0, D("2.342"), D(30))]
    assert math.isclose(1.5 * 2 * math.sqrt(0.1 / 0.5), 1.3416407864998738)
    assert req["wcet_method"] == "static" and req["robot_id"] == "amr-07"
    legs = req["pta"]["route"]["legs"]
    assert [(leg["shape"], leg["motion"], leg["length_squared"]) for leg in legs] == [
        ("trapezoid", "9", "16"), ("trapezoid", "7.5", "9"), ("triangle", "1.342", "0.01")]
    assert req["pta"]["locations"] == [{"id": "leg-1", "release": "0", "wcet": "10", "deadline": "30"},
                                       {"id": "leg-2", "release": "0", "wcet": "8.5", "deadline": "30"},
                                       {"id": "leg-3", "release": "0", "wcet": "2.342", "deadline": "30"}]
    assert pta_hash(req["pta"]).startswith("sha256:")


def test_rounding_up_is_exact_at_the_boundary() -> None:
    lim = Limits.checked(1, 1)
    # L = 1 m with v = a = 1 reaches v exactly: T = 1 + 1 = 2 s, no rounding.
    assert motion_bound(Fraction(1), lim, 3) == (D(2), "trapezoid")
    # L = 0.25 m: triangular, T = 2 sqrt(0.25) = 1 s exactly.
    assert motion_bound(Fraction(1, 16), lim, 3) == (D(1), "triangle")
    # L = sqrt(2) m (a diagonal): T = sqrt(2) + 1 = 2.41421356... -> 2.415 at 3 places, 3 at 0 places.
    assert motion_bound(Fraction(2), lim, 3) == (D("2.415"), "trapezoid")
    assert motion_bound(Fraction(2), lim, 0) == (D(3), "trapezoid")
    assert motion_bound(Fraction(0), lim, 3) == (D(0), "none")


def test_deadlines_per_waypoint_mission_and_proportional() -> None:
    doc = {**ROUTE, "waypoints": [{"x": 4, "y": 0, "deadline": 12}, {"x": 4, "y": 3, "deadline": 25},
                                  {"x": 4, "y": D("3.1"), "deadline": 40}]}
    assert [j["deadline"] for j in request(doc, deadline=D(30))["jobs"]] == [12, 25, D(30)]  # capped by the mission
    # Proportional: leg i is due at its share of the cumulative WCET (10, 18.5, 20.842 of 20.842), rounded down.
    jobs = request(ROUTE, deadline=D(30), split="proportional")["jobs"]
    # 30 * 10 / 20.842 = 14.39401..., 30 * 18.5 / 20.842 = 26.62892...
    assert [j["deadline"] for j in jobs] == [D("14.394"), D("26.628"), D(30)]
    jobs = request(ROUTE, deadlines=[D(11), D(20), D(23)])["jobs"]
    assert [j["deadline"] for j in jobs] == [11, 20, 23]


def test_the_nav2_panel_format_and_planned_path_lengths() -> None:
    panel = {"robot_id": "r", "start": [0, 0],
             "waypoints": {"waypoint1": {"pose": [0, 3, 0], "orientation": [0, 0, 0, 1]},
                           "waypoint0": {"pose": [3, 0, 0], "orientation": [0, 0, 0, 1]},
                           "waypoint10": {"pose": [0, 0, 0], "orientation": [0, 0, 0, 1]}}}
    req = request(panel, robot_id="r", limits=Limits.checked(1, 1), deadline=D(100))
    # Ordered waypoint0, waypoint1, waypoint10: 3 m, sqrt(18) m, 3 m.
    assert [leg["length_squared"] for leg in req["pta"]["route"]["legs"]] == ["9", "18", "9"]
    assert [j["wcet"] for j in req["jobs"]] == [D(4), D("5.243"), D(4)]  # sqrt(18) + 1 = 5.2426...
    detour = {**ROUTE, "waypoints": [{"x": 4, "y": 0, "path_length": 6}]}
    assert request(detour, deadline=D(30))["jobs"][0]["wcet"] == D("13")  # 1.5 * (6 + 2) + 1


@pytest.mark.parametrize("doc, opts, field", [
    ({**ROUTE, "waypoints": [{"x": 1}]}, {}, "waypoints[0]: missing 'y'"),
    ({**ROUTE, "waypoints": [{"x": 1, "y": "north"}]}, {}, "waypoints[0].y: 'north' is not a number"),
    ({**ROUTE, "waypoints": [{"pose": [1, True]}]}, {}, "waypoints[0].pose[1]: must be a number"),
    ({**ROUTE, "waypoints": []}, {}, "waypoints: is empty"),
    ({**ROUTE, "limits": {**ROUTE["limits"], "max_speed": 0}}, {}, "limits.max_speed: must be > 0"),
    ({**ROUTE, "limits": {**ROUTE["limits"], "max_accel": -1}}, {}, "limits.max_accel: must be > 0"),
    ({**ROUTE, "limits": {**ROUTE["limits"], "safety_factor": D("0.9")}}, {}, "limits.safety_factor: must be >= 1"),
    ({**ROUTE, "limits": {"max_accel": 1}}, {}, "limits.max_speed: missing"),
    ({**ROUTE, "waypoints": [{"x": 1, "y": 1, "dwell": -2}]}, {}, "waypoints[0].dwell: must be >= 0"),
    ({k: v for k, v in ROUTE.items() if k != "start"}, {}, "start: missing"),
    ({k: v for k, v in ROUTE.items() if k != "robot_id"}, {}, "robot_id: missing"),
    (ROUTE, {"deadline": None}, "waypoints[0].deadline: no deadline"),
    ({**ROUTE, "waypoints": [{"x": 1, "y": 0, "deadline": 20}, {"x": 2, "y": 0, "deadline": 10}]}, {},
     "waypoints[1].deadline: deadline 10 is before the previous leg's 20"),
    ({"poses": "nope"}, {}, "poses: must be a list"),
    ({"robot": 1}, {}, "waypoints: missing"),
])
def test_bad_files_give_an_error_naming_the_field(doc: Any, opts: dict[str, Any], field: str) -> None:
    with pytest.raises(ExtractError) as info:
        request(doc, **{"deadline": D(60), **opts})
    assert info.value.message.startswith(field), info.value.message


def test_yaml_files_keep_decimals_exact_and_errors_name_the_field(tmp_path: Path) -> None:
    f = tmp_path / "route.yaml"
    f.write_text("robot_id: amr-07\nstart: [0, 0]\nlimits: {max_speed: 0.3, max_accel: 0.1}\n"
                 "waypoints:\n  - {x: 0.9, y: 0}\n")
    route = load_route(f)
    assert route.waypoints[0].pose.x == D("0.9") and route.limits == {"max_speed": D("0.3"), "max_accel": D("0.1")}
    # 0.9 m at v = 0.3, a = 0.1: v^2/a = 0.9 exactly, so T = 3 + 3 = 6 s (no float noise).
    assert build_request(route, Options(deadline=D(10)))["jobs"][0]["wcet"] == D(6)
    f.write_text("waypoints:\n  - {x: .inf, y: 0}\n")
    with pytest.raises(ExtractError, match=r"waypoints\[0\].x"):
        load_route(f)
    f.write_text("waypoints: [\n")
    with pytest.raises(ExtractError, match="not valid YAML"):
        load_route(f)


FOLLOW_WAYPOINTS_GOAL = "geometry_msgs/PoseStamped[] poses\n"


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_recorded_follow_waypoints_goal_and_its_start_pose(tmp_path: Path, storage: str) -> None:
    ts = typestore_humble()
    register_msg(ts, "nav2_msgs/action/FollowWaypoints_Goal", FOLLOW_WAYPOINTS_GOAL)
    pose_t = "geometry_msgs/msg/PoseStamped"
    goal = ts.types["nav2_msgs/action/FollowWaypoints_Goal"](poses=[])
    for x, y in ((4.0, 0.0), (4.0, 3.0)):
        goal.poses.append(default_message(ts, pose_t, {"pose.position.x": x, "pose.position.y": y,
                                                       "header.frame_id": "map"}))
    bag = tmp_path / "goal_bag"
    with BagWriter(bag, storage=storage, typestore=ts) as w:
        w.write("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", 1_000, {"pose.pose.position.x": 0.0})
        w.write("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", 2_000,
                {"pose.pose.position.x": 1.0, "pose.pose.position.y": 0.0})
        w.write("/follow_waypoints/goal", "nav2_msgs/action/FollowWaypoints_Goal", 3_000, goal)
        w.write("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", 4_000, {"pose.pose.position.x": 9.0})
    route = load_route(bag)
    assert route.start is not None and route.start.x == 1 and route.frame_id == "map"
    req = build_request(route, Options(robot_id="r", limits=Limits.checked(1, D("0.5")), deadline=D(20)))
    # From (1, 0): 3 m -> 3 + 2 = 5 s; then 3 m -> 5 s.
    assert [j["wcet"] for j in req["jobs"]] == [D(5), D(5)]
    with pytest.raises(ExtractError, match="goal: index 3 out of range"):
        load_route(bag, goal_index=3)


def test_a_bag_without_a_goal_is_named(tmp_path: Path) -> None:
    bag = tmp_path / "no_goal.mcap"
    with BagWriter(tmp_path / "nogoal", storage="mcap") as w:
        w.write("/odom", "nav_msgs/msg/Odometry", 1)
    with pytest.raises(ExtractError, match="goal: the recording holds no FollowWaypoints"):
        load_route(tmp_path / "nogoal")
    with pytest.raises(ExtractError, match="does not exist"):
        load_route(bag)


def test_the_cli_writes_a_request_veriros_admit_takes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "route.yaml"
    f.write_text("start: {x: 0, y: 0}\nwaypoints:\n  - {x: 4, y: 0}\n  - {x: 4, y: 3}\n")
    out = tmp_path / "mission.json"
    assert veriros_main(["extract", str(f), "--robot-id", "amr-07", "--max-speed", "1", "--max-accel", "0.5",
                         "--safety-factor", "1.5", "--dwell", "1", "--deadlines", "12,25", "--out", str(out),
                         "--perception-bound", "0.05"]) == 0
    req = json.loads(out.read_text())
    assert req["mission_id"] == "route" and [j["wcet"] for j in req["jobs"]] == [10, 8.5]
    assert req["properties"]["probabilistic"] == [{"id": "perception_fail", "bound": 0.05}]
    assert veriros_main(["extract", str(f), "--robot-id", "r", "--max-speed", "0", "--max-accel", "1",
                         "--deadline", "9"]) == 1
    assert "limits.max_speed: must be > 0" in capsys.readouterr().err


DOCS = Path(__file__).resolve().parents[2] / "docs" / "extract.md"


def test_the_docs_first_example_runs_as_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    text = DOCS.read_text()
    yaml_block = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    command = text.split("```sh\n", 1)[1].split("```", 1)[0].splitlines()
    extract = " ".join(line.rstrip("\\").strip() for line in command[:2])
    (tmp_path / "route.yaml").write_text(yaml_block)
    monkeypatch.chdir(tmp_path)
    args = extract.split()[1:]  # after `.venv/bin/veriros`
    assert veriros_main(args) == 0
    req = json.loads((tmp_path / "mission.json").read_text())
    assert [j["deadline"] for j in req["jobs"]] == [40, 70, 90]
    assert req["jobs"][2]["id"] == "dock"


def test_three_number_waypoint_lists_are_x_y_yaw() -> None:
    # a route of 20 m: read as [x, y, z], the yaw values (up to 3.1 rad) would add metres that do not exist
    req = request({"start": [0, 0], "waypoints": [[10, 0, D("1.57")], [10, 10, D("3.1")]]},
                  robot_id="r", limits=Limits.checked(1, 1), deadline=D(100))
    legs = req["pta"]["route"]["legs"]
    assert [leg["length_squared"] for leg in legs] == ["100", "100"]
    assert [leg["to"] for leg in legs] == [{"x": "10", "y": "0", "z": "0"}, {"x": "10", "y": "10", "z": "0"}]
    under_pose = request({"start": [0, 0], "waypoints": [{"pose": [3, 4, 12]}]}, limits=Limits.checked(1, 1),
                         robot_id="r", deadline=D(100))
    assert under_pose["pta"]["route"]["legs"][0]["length_squared"] == "169"  # [x, y, z] under pose:


def test_named_locations_keep_the_files_order_and_names() -> None:
    req = request({"start": [0, 0], "waypoints": {"zulu": [1, 0, 0], "alpha": {"x": 1, "y": 1}, "mike": [0, 1]}},
                  robot_id="r", limits=Limits.checked(1, 1), deadline=D(100))
    assert [j["id"] for j in req["jobs"]] == ["zulu", "alpha", "mike"]


def test_a_ros_parameter_file_with_a_nested_waypoint_list(tmp_path: Path) -> None:
    f = tmp_path / "params.yaml"
    f.write_text("waypoint_follower:\n  ros__parameters:\n    loop_rate: 20\n    waypoints:\n"
                 "      - {id: 1, x: 2.0, y: 0.0}\n      - {id: 2, x: 2.0, y: 2.0}\n")
    route = load_route(f)
    assert [w.id for w in route.waypoints] == ["1", "2"]  # integer ids are names
    with pytest.raises(ExtractError, match="ros__parameters"):
        parse_route({"node": {"ros__parameters": {"loop_rate": 20}}})


def test_gps_waypoints_in_the_local_tangent_plane() -> None:
    # 0.001 degrees of latitude is about 111 m north; of longitude at 48 deg about 74.5 m east
    doc = {"waypoints": [{"latitude": 48.0, "longitude": 11.0}, {"latitude": 48.001, "longitude": 11.0},
                         {"latitude": 48.001, "longitude": 11.001}]}
    route = parse_route(doc)
    assert route.waypoints[0].pose == Pose(D(0), D(0), D(0))  # the plane's origin is the first waypoint
    north, east = route.waypoints[1].pose, route.waypoints[2].pose
    assert abs(north.x) < D("0.01") and D(111) < north.y < D(111.3)
    assert D("74.5") < east.x < D("74.8") and abs(east.y - north.y) < D("0.01")
    with pytest.raises(ExtractError, match="mixes GPS"):
        parse_route({"waypoints": [{"latitude": 48.0, "longitude": 11.0}, {"x": 1, "y": 1}]})
    with pytest.raises(ExtractError, match="latitude: must be within"):
        parse_route({"waypoints": [{"latitude": 98.0, "longitude": 11.0}]})
    given = parse_route({**doc, "gps_origin": {"latitude": 48.0, "longitude": 10.999}})
    assert D(74) < given.waypoints[0].pose.x < D(75)


def test_length_squared_of_float32_coordinates_is_a_canonical_decimal() -> None:
    import numpy as np

    x, y = float(np.float32(12.345678)), float(np.float32(-7.654321))  # 12.345678329467773, ...
    req = request({"start": [0, 0], "waypoints": [[x, y]]}, robot_id="r", limits=Limits.checked(1, 1), deadline=D(100))
    ls = req["pta"]["route"]["legs"][0]["length_squared"]
    assert "/" not in ls and D(ls) == D(repr(x)) ** 2 + D(repr(y)) ** 2


def test_coordinate_columns_flat_pairs_lat_lon_and_numbered_gps_points() -> None:
    cols = parse_route({"node": {"ros__parameters": {"waypoints": {"x": [1, 2], "y": [0, 0], "z": [0, 0]}}}})
    assert [(w.pose.x, w.pose.y) for w in cols.waypoints] == [(1, 0), (2, 0)]
    flat = parse_route({"/**": {"ros__parameters": {"waypoints": [D("1.0"), D("0.5"), -1, D("0.5")]}}})
    assert [(w.pose.x, w.pose.y) for w in flat.waypoints] == [(1, D("0.5")), (-1, D("0.5"))]
    with pytest.raises(ExtractError, match="odd length"):
        parse_route({"waypoints": [1, 2, 3]})
    short = {"waypoints": [{"name": "A", "lat": 55.0, "lon": 37.0}, {"name": "B", "lat": 55.0, "lon": 37.001}]}
    assert [w.id for w in parse_route(short).waypoints] == ["A", "B"]
    numbered = parse_route({1: {"latitude": 35.9, "longitude": 126.9}, 2: {"latitude": 35.9, "longitude": 126.901}})
    assert [w.id for w in numbered.waypoints] == ["1", "2"] and D(90) < numbered.waypoints[1].pose.x < D(91)
