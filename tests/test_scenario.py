"""Scenario files (coopmpc.scenario): the built-ins encode the paper, bad input is rejected.

Bad inputs are built by loading the YAML of paper-1 and mutating one thing; each kind of
mistake must raise ScenarioError with a message naming the offending field.
"""

from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest
import yaml
from helpers import PI, Case, case

from coopmpc import build
from coopmpc.scenario import ScenarioError, builtin_scenarios, load_scenario, parse_scenario


def packaged_yaml(name: str) -> dict:
    """The packaged scenario file as plain data, with YAML anchors/aliases unshared.

    (yaml.safe_load returns one shared object for an anchor and its aliases: mutating
    agent 1's arm would silently mutate agent 2's. A JSON round trip makes copies.)
    """
    text = (resources.files("coopmpc") / "scenarios" / f"{name}.yaml").read_text()
    return json.loads(json.dumps(yaml.safe_load(text)))


@pytest.fixture(scope="module")
def paper1_data() -> dict:
    return packaged_yaml("paper-1")


@pytest.fixture
def data(paper1_data) -> dict:
    """A fresh, independent copy of paper-1's data to mutate."""
    return json.loads(json.dumps(paper1_data))


@pytest.fixture(scope="module")
def paper1():
    return case("paper-1")


def rejection(data: dict) -> str:
    """The message of the ScenarioError that parsing and building ``data`` must raise."""
    with pytest.raises(ScenarioError) as info:
        build(parse_scenario(data))
    return str(info.value)


# ----------------------------------------------------------------------------- built-ins


def test_builtin_scenarios_are_listed_and_load():
    names = builtin_scenarios()
    assert {"paper-1", "paper-2", "paper-1-as-printed"} <= set(names)
    for name in names:
        s = load_scenario(name)  # the schema alone: works without the robot models too
        assert s.name == name
    for name in ("paper-1", "paper-2", "paper-1-as-printed", "ground-4-3d"):
        p = build(load_scenario(name))
        assert p.x0.shape == (p.system.nx,) and p.x_des.shape == (p.system.nx,)


def test_unmodified_data_parses(data):
    s = build(parse_scenario(data))
    assert s.system.nx == 16 and s.system.nu == 8  # x in R^16, u in R^8 (paper, scenario 1)


def test_load_by_path(tmp_path, paper1_data):
    path = tmp_path / "copy.yaml"
    path.write_text(yaml.safe_dump(paper1_data))
    s = Case(load_scenario(path))
    np.testing.assert_allclose(s.x0, case("paper-1").x0)


def test_paper_settings_scenario_1():
    """h = 0.1 s, T_p = 0.3 s, 80 s, Q = 10 I_16, R = 2 I_8, |u_ij| <= 10, sphere [5, 5, 1] radius 2."""
    for name in ("paper-1", "paper-1-as-printed"):
        s = case(name)
        c = s.controller
        assert (c.h, c.horizon, c.duration) == (0.1, 0.3, 80)
        assert c.weights.Q == 10 and c.weights.R == 2
        assert c.input_set == "box"
        assert [a.bounds.u_max for a in s.agents] == [[10] * 4] * 2
        (obstacle,) = s.obstacles
        assert list(obstacle.center) == [5, 5, 1] and list(obstacle.semi_axes) == [2, 2, 2]
        assert s.system.nx == 16 and s.system.nu == 8
    as_printed = load_scenario("paper-1-as-printed").controller.weights
    assert as_printed.P == "Q" and as_printed.input_cost == "absolute"  # P = Q, u^T R u as printed


def test_paper_settings_scenario_2():
    """h = 0.1 s, T_p = 0.5 s, 100 s, Q = 0.5 I_20, R = 0.5 I_12, no obstacle."""
    s = case("paper-2")
    c = s.controller
    assert (c.h, c.horizon, c.duration) == (0.1, 0.5, 100)
    assert c.weights.Q == 0.5 and c.weights.R == 0.5
    assert s.obstacles == []
    assert s.system.nx == 20 and s.system.nu == 12
    assert [a.bounds.u_max for a in s.agents] == [[10] * 4] * 3


@pytest.mark.parametrize("name", ["paper-1", "paper-2"])
def test_joint_bounds_are_the_papers(name):
    """eps < a_11 < pi/2 - eps, -pi/2 + eps < a_21 < -eps, |a_i2| < pi/2 - eps (agent 3 mirrors 1)."""
    s = load_scenario(name)
    eps = s.agents[0].bounds.q_lower[2]
    assert 0 < eps < 0.2
    for a in s.agents:
        lo, hi = a.bounds.q_lower, a.bounds.q_upper
        assert lo[:2] == [None, None] and hi[:2] == [None, None]  # the bases are unbounded
        if a.q0[2] > 0:
            assert (lo[2], hi[2]) == pytest.approx((eps, PI / 2 - eps), abs=1e-9)
        else:
            assert (lo[2], hi[2]) == pytest.approx((-PI / 2 + eps, -eps), abs=1e-9)
        assert (lo[3], hi[3]) == pytest.approx((-PI / 2 + eps, PI / 2 - eps), abs=1e-9)
        # the singularity bound excludes sin(a1) = 0 but not the joint range
        assert 0 < a.det_min < np.sin(eps) ** 2


# ----------------------------------------------------------------------------- rejections


def _set(path: str, value):
    """A mutation setting data[path] (keys and list indices separated by '/')."""

    def mutate(d):
        keys = [int(k) if k.lstrip("-").isdigit() else k for k in path.split("/")]
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value

    return mutate


BAD = [
    # wrong dimensions
    ("q0 with 3 entries", _set("agents/0/q0", [0.0, 0.0, 0.785]), ["agents[0]", "q0", "3 entries"]),
    ("q_des with 5 entries", _set("agents/1/q_des", [0.0] * 5), ["agents[1]", "q_des"]),
    ("Q list of wrong length", _set("controller/weights/Q", [10.0] * 15), ["controller.weights.Q", "16"]),
    ("R list of wrong length", _set("controller/weights/R", [2.0] * 7), ["controller.weights.R", "8"]),
    ("object pose with 3 entries", _set("object_pose0", [0, -2.2, 0.9]), ["object_pose0", "3 entries"]),
    ("object velocity with 6 entries", _set("object_velocity0", [0.0] * 6), ["object_velocity0"]),
    ("u_max of wrong length", _set("agents/0/bounds/u_max", [10, 10]), ["agents[0]", "u_max"]),
    (
        "q_lower of wrong length",
        _set("agents/1/bounds/q_lower", [None, None, -1.5]),
        ["agents[1]", "q_lower"],
    ),
    ("semi-axes with 2 entries", _set("object/body/semi_axes", [0.1, 0.2]), ["object.body.semi_axes"]),
    ("unknown task coordinate", _set("task", ["x", "y", "z", "roll"]), ["task", "roll"]),
    # inertia matrices
    (
        "object inertia negative",
        _set("object/inertia", [0.03, -0.03, 0.001]),
        ["object.inertia", "positive definite"],
    ),
    (
        "object inertia indefinite",
        _set("object/inertia", [[1, 2, 0], [2, 1, 0], [0, 0, 1]]),
        ["object.inertia", "positive definite"],
    ),
    (
        "object inertia not symmetric",
        _set("object/inertia", [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]),
        ["object.inertia", "symmetric"],
    ),
    (
        "base inertia singular",
        _set("agents/1/base/inertia", [0.0, 0.2, 0.2]),
        ["agents[1].base.inertia", "positive"],
    ),
    (
        "link inertia negative",
        _set("agents/0/arm/joints/1/link/inertia", [-0.01, 0.01, 0.01]),
        ["agents[0].arm.joints[1].link.inertia", "positive semidefinite"],
    ),
    (
        "link inertia not symmetric",
        _set("agents/0/arm/joints/0/link/inertia", [[1, 0, 0.5], [0, 1, 0], [0, 0, 1]]),
        ["agents[0].arm.joints[0].link.inertia", "symmetric"],
    ),
    ("inertia of wrong shape", _set("object/inertia", [[1, 0], [0, 1]]), ["object.inertia"]),
    # ellipsoids
    (
        "object semi-axis negative",
        _set("object/body/semi_axes", [0.15, -0.15, 0.6]),
        ["object.body.semi_axes", "positive"],
    ),
    (
        "obstacle semi-axis negative",
        _set("obstacles/0/semi_axes", [2, 2, -2]),
        ["obstacles[0].semi_axes", "positive"],
    ),
    (
        "agent body semi-axis zero",
        _set("agents/1/body/semi_axes", [0.4, 0.0, 1.0]),
        ["agents[1].body.semi_axes", "positive"],
    ),
    ("agent body on an unknown frame", _set("agents/0/body/frame", "wheel"), ["body.frame", "wheel"]),
    # negative masses and non-physical settings
    ("negative object mass", _set("object/mass", -0.4), ["object.mass"]),
    ("zero sampling period", _set("controller/h", 0.0), ["controller.h"]),
    ("horizon not a multiple of h", _set("controller/horizon", 0.25), ["controller", "horizon"]),
    # states inconsistent with the grasps
    ("initial object pose off the grasps", _set("object_pose0/0", 0.1), ["agents[0]", "q0", "residual"]),
    ("initial joints off the grasp", _set("agents/1/q0/3", -0.7), ["agents[1]", "q0", "residual"]),
    ("desired object pose off the grasps", _set("object_pose_des/1", 10.2), ["q_des", "residual"]),
    ("desired joints off the grasp", _set("agents/0/q_des/2", 0.7), ["agents[0]", "q_des", "residual"]),
    # bodies in an obstacle or in each other
    (
        "obstacle on the object's start",
        _set("obstacles/0/center", [0.0, -2.2071, 0.9071]),
        ["initial state", "clearance object / sphere"],
    ),
    (
        "obstacle on the goal",
        _set("obstacles/0/center", [10.0, 10.0, 0.9071]),
        ["desired state", "clearance object / sphere"],
    ),
    (
        "agent bodies overlapping",
        _set("agents/1/body/semi_axes", [0.4, 3.0, 1.0]),
        ["clearance agent1 / agent2"],
    ),
    # bounds
    (
        "start beyond a joint bound",
        _set("agents/0/bounds/q_upper/3", 0.5),
        ["initial state", "agent1.a2 joint bound"],
    ),
    (
        "start beyond a speed bound",
        _set("object_velocity0", [0.0, 2.0, 0.0, 0.0]),
        ["initial state", "speed bound"],
    ),
    # typos
    ("unknown top-level field", _set("obstacle", []), ["obstacle: not a field; did you mean 'obstacles'?"]),
    ("unknown controller field", _set("controller/horizn", 0.3), ["controller.horizn"]),
    ("unknown agent field", _set("agents/0/graps", {"xyz": [0, 0, -0.5]}), ["agents[0].graps"]),
    ("unknown weights field", _set("controller/weights/Qf", 1.0), ["controller.weights.Qf"]),
    ("missing field", lambda d: d.pop("object_pose_des"), ["object_pose_des", "Field required"]),
]


@pytest.mark.parametrize("mutate, expected", [pytest.param(m, e, id=i) for i, m, e in BAD])
def test_bad_input_is_rejected_naming_the_field(data, mutate, expected):
    mutate(data)
    message = rejection(data)
    for part in expected:
        assert part in message, f"{part!r} not in the rejection message:\n{message}"


def test_start_at_a_joint_bound_is_rejected(data):
    a1 = data["agents"][0]["q0"][2]
    data["agents"][0]["bounds"]["q_lower"][2] = a1  # the start (and the goal) sit exactly on the bound
    assert "agent1.a1 joint bound" in rejection(data)


def singular_start(paper1) -> tuple[list[float], list[float], list[float]]:
    """A consistent start with agent 1 at the singularity a_11 = 0.

    Agent 1 holds the object with a straight-up upper arm (a1 = 0, a2 = phi_O); the
    object is tilted (phi_O = pi/2 + 0.3) so that agent 2 can reach it regularly.
    """
    sy = paper1.system
    phi = PI / 2 + 0.3
    q1 = np.array([0.0, 0.0, 0.0, phi])
    terms = sy.agent_terms[0](q1, np.zeros(4))
    p_E, R_E = np.array(terms[10]).ravel(), np.array(terms[11])
    R_O = R_E @ sy.grasps[0].rotation.T
    x_O = np.r_[p_E - R_O @ np.array(sy.grasps[0].xyz), phi]
    q, residual = sy.inverse_kinematics(x_O, np.r_[q1, 0.0, -3.9, -1.45, 0.2])
    assert residual < 1e-10 and abs(q[2]) < 1e-12
    return x_O.tolist(), q[:4].tolist(), q[4:].tolist()


def test_start_at_a_singularity_is_rejected(data, paper1):
    """a_11 = 0 alone (joint bounds relaxed, bodies shrunk): rejected for det(J J^T) < eps."""
    x_O, q1, q2 = singular_start(paper1)
    data["object_pose0"], data["agents"][0]["q0"], data["agents"][1]["q0"] = x_O, q1, q2
    data["agents"][0]["bounds"]["q_lower"][2] = None  # let only the singularity constraint act
    data["agents"][0]["bounds"]["q_upper"][3] = None
    for a, side in zip(data["agents"], (-1, 1), strict=True):  # no body overlap in this pose
        a["body"] = {"frame": "base", "center": [0, 0.3 * side, 0.6], "semi_axes": [0.4, 0.5, 1.0]}
    message = rejection(data)
    assert "initial state: agent1 det(J J^T)" in message
    assert "joint bound" not in message and "clearance" not in message and "residual" not in message


def test_start_at_a1_zero_violates_the_joint_bound(data, paper1):
    """With the paper's bounds, a_11 = 0 is also outside eps < a_11."""
    x_O, q1, q2 = singular_start(paper1)
    data["object_pose0"], data["agents"][0]["q0"], data["agents"][1]["q0"] = x_O, q1, q2
    message = rejection(data)
    assert "agent1.a1 joint bound" in message and "agent1 det(J J^T)" in message


def test_unknown_builtin_name_is_rejected():
    with pytest.raises(ScenarioError) as info:
        load_scenario("paper-3")
    message = str(info.value)
    assert "paper-3" in message and "paper-1" in message and "paper-2" in message


def test_missing_or_malformed_files_are_rejected(tmp_path):
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "nothing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ScenarioError, match="not valid YAML"):
        load_scenario(bad)
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(ScenarioError, match="mapping"):
        load_scenario(listing)


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


def test_grasp_turned_by_half_a_turn_is_rejected(paper1_data):
    """sin(angle) * axis is zero at pi as well: a gripper flipped about its axis must not pass."""
    data = json.loads(json.dumps(paper1_data))
    eu = list(data["agents"][0]["grasp"].get("euler", [0.0, 0.0, 0.0]))
    eu[0] += np.pi  # the end-effector would have to be turned by pi about x to hold this grasp
    data["agents"][0]["grasp"]["euler"] = eu
    expected = r"agents\[0\] \(agent1\)\.q0: the initial state is not consistent"
    with pytest.raises(ScenarioError, match=expected):
        build(parse_scenario(data))


# ----------------------------------------------------------------------------- varying a scenario


def test_with_changes_revalidates_and_leaves_the_original():
    base = load_scenario("paper-1")
    changed = base.with_changes(
        {"obstacles.0.center": [5, 4, 1], "object.mass": 0.5, "controller.horizon": 0.5}
    )
    assert list(changed.obstacles[0].center) == [5, 4, 1] and changed.object.mass == 0.5
    assert changed.controller.intervals == 5
    assert list(base.obstacles[0].center) == [5, 5, 1] and base.object.mass == 0.4
    with pytest.raises(ScenarioError, match="object.mass"):
        base.with_changes({"object.mass": -1.0})
    with pytest.raises(ScenarioError, match=r"obstacles\.3 is not an index"):
        base.with_changes({"obstacles.3.center": [0, 0, 0]})
    with pytest.raises(ScenarioError, match="objet is not a field"):
        base.with_changes({"objet.mass": 1.0})


def test_auto_joints_are_the_printed_ones():
    """q0: auto and q_des: auto (inverse kinematics from the grasps) find the paper's joints."""
    data = packaged_yaml("paper-1")
    printed = Case(parse_scenario(data))
    for agent in data["agents"]:
        agent["q0"] = agent["q_des"] = "auto"
    auto = Case(parse_scenario(data))
    np.testing.assert_allclose(auto.x0, printed.x0, atol=1e-9)
    np.testing.assert_allclose(auto.x_des, printed.x_des, atol=1e-9)
    recorded = auto.problem.data["agents"][0]
    np.testing.assert_allclose(recorded["q0"], printed.x0[8:12], atol=1e-9)  # resolved in the record


def test_auto_joints_that_violate_a_bound_are_rejected_by_name(data):
    """A seed on the other elbow branch: the solution found breaks agent 1's bounds, and says so."""
    data["agents"][0]["q0"] = "auto"
    data["agents"][0]["q_seed"] = [0.0, 0.0, -0.8, -0.8]
    message = rejection(data)
    assert "initial state: agent1.a1 joint bound" in message


def test_duplicate_names_are_rejected(data):
    data["agents"][1]["name"] = "agent1"
    assert "names ['agent1'] are used more than once" in rejection(data)


def test_a_typo_in_a_solver_option_is_rejected_when_building(data):
    data["controller"]["solver"] = "sqp"
    data["controller"]["solver_options"] = {"max_iters": 10}
    message = rejection(data)
    assert "controller.solver_options" in message and "did you mean 'max_iter'" in message
    data["controller"]["solver_options"] = {"hpipm": {"mode": "fastest"}}
    assert "hpipm.mode" in rejection(data)
    data["controller"]["solver"] = "ipopt"
    data["controller"]["solver_options"] = {"ipopt.tolerance": 1e-6}
    assert "No such IPOPT option: tolerance" in rejection(data)
    data["controller"]["solver_options"] = {"ipopt.tol": "tight"}
    assert "wrong type" in rejection(data)
    data["controller"]["solver"] = "ipopt2"
    data["controller"]["solver_options"] = {}
    assert "did you mean 'ipopt'" in rejection(data)


def test_relative_urdf_paths_are_stored_absolute(tmp_path):
    """A scenario recorded in a result loads from any working directory."""
    data = packaged_yaml("paper-1")
    data["agents"][0]["arm"] = {"urdf": "robots/arm.urdf", "root": "a", "tip": "b"}
    scenario = parse_scenario(data, base_dir=tmp_path)
    assert scenario.agents[0].arm.urdf == str(tmp_path / "robots" / "arm.urdf")
