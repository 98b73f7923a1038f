"""Module assemblies -> dyad model, mobility (eq. 3.1), 6-DOF conditions, section 4.4 robot."""

from __future__ import annotations

import copy
import json
import math
from importlib import resources
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from kinematics import se3
from kinematics.examples import section44_robot, thesis_robot
from kinematics.modules import (
    AssemblyError,
    compile_assembly,
    cos_sin_deg,
    grubler_kutzbach,
    leg_rank,
    leg_screws,
    mobility,
    rot_deg,
    section44_assembly,
    six_dof_problems,
    thesis_assembly,
)
from kinematics.validation import ModelValidationError, validate_robot_document
from tests.kinematics.jsonfuzz import json_values, node_paths, replaced


def _dump(robot) -> str:
    return json.dumps(robot.to_dict())


# ------------------------------------------------------------ exact parts
def test_thesis_assembly_compiles_to_thesis_robot_exactly() -> None:
    compiled = compile_assembly(thesis_assembly())
    ref = thesis_robot()
    assert _dump(compiled) == _dump(ref)  # repr of every float, -0.0 included
    for lc, lr in zip(compiled.legs, ref.legs, strict=True):
        for dc, dr in zip(lc.dyads, lr.dyads, strict=True):
            assert np.array_equal(dc.T0, dr.T0)
            assert np.array_equal(dc.twist, dr.twist)
            assert dc.actuated == dr.actuated
        assert np.array_equal(lc.leg_end, lr.leg_end)
    assert np.array_equal(compiled.platform_points, ref.platform_points)
    assert np.array_equal(compiled.T_world_base, ref.T_world_base)
    assert np.array_equal(compiled.T_platform_tool, ref.T_platform_tool)
    assert compiled.meta["assembly"]["name"] == "thesis-6.1-rrrs"


@given(st.integers(-24, 24))
def test_cos_sin_deg_at_multiples_of_15(k: int) -> None:
    deg = 15.0 * k
    c, s = cos_sin_deg(deg)
    assert c == pytest.approx(math.cos(math.radians(deg)), abs=1e-15)
    assert s == pytest.approx(math.sin(math.radians(deg)), abs=1e-15)
    assert c * c + s * s == pytest.approx(1.0, abs=4.5e-16)  # one rounding per square


def test_cos_sin_deg_special_values() -> None:
    assert cos_sin_deg(120.0) == (-0.5, math.sqrt(3.0) / 2.0)
    assert cos_sin_deg(-90.0) == (0.0, -1.0)
    assert cos_sin_deg(37.0) == (math.cos(math.radians(37.0)), math.sin(math.radians(37.0)))


@settings(max_examples=60)
@given(st.sampled_from("xyz"), st.floats(-720, 720, allow_nan=False))
def test_rot_deg_matches_scipy(axis: str, deg: float) -> None:
    R_ref = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    assert np.allclose(rot_deg(axis, deg), R_ref, atol=1e-12)


def test_connector_sequence_is_intrinsic() -> None:
    doc = thesis_assembly()
    R = compile_assembly(doc).legs[0].dyads[1].T0[:3, :3]
    R_ref = Rotation.from_euler("XZ", [-90, -90], degrees=True).as_matrix()  # intrinsic
    assert np.allclose(R, R_ref, atol=1e-15)


# ----------------------------------------------------------------- mobility
def test_grubler_kutzbach_thesis_numbers() -> None:
    # Section 3.2: n = 11 links, g = 12 joints, sum f = 18 -> M = 6.
    assert grubler_kutzbach(11, [1] * 9 + [3] * 3) == 6
    # A single serial 6R arm: n = 7 links, g = 6 joints -> 6.
    assert grubler_kutzbach(7, [1] * 6) == 6
    # A four-bar linkage counted spatially: n = 4, g = 4 revolute -> -2 (overconstrained).
    assert grubler_kutzbach(4, [1] * 4) == -2


def test_mobility_of_robots_and_assemblies() -> None:
    assert mobility(thesis_robot()) == 6
    assert mobility(thesis_assembly()) == 6
    assert mobility(section44_robot()) == 6
    assert mobility(section44_assembly()) == 6
    assert six_dof_problems(thesis_robot()) == []
    assert six_dof_problems(section44_robot()) == []


def _drop_joint(doc: dict, leg: int, joint_type: str) -> dict:
    d = copy.deepcopy(doc)
    parts = d["legs"][leg]["parts"]
    k = next(k for k, p in enumerate(parts) if p["type"] == joint_type)
    del parts[k]
    return d


def test_leg_missing_a_joint_fails_6dof() -> None:
    doc = _drop_joint(thesis_assembly(), 1, "bend")
    assert mobility(doc) == 5
    robot = compile_assembly(doc)
    assert mobility(robot) == 5
    problems = dict(six_dof_problems(robot))
    assert "legs[1].dyads" in problems
    assert "2 joints + spherical = 5 DOF" in problems["legs[1].dyads"]
    assert "M = 6 - 3*3 + 8 = 5" in problems["legs"]
    with pytest.raises(ModelValidationError) as exc:
        validate_robot_document(robot.to_dict())
    paths = [e.path for e in exc.value.errors]
    assert "legs[1].dyads" in paths and "legs" in paths


def test_too_many_actuators_fails() -> None:
    doc = thesis_assembly()
    doc["legs"][0]["parts"][3]["type"] = "revolute-actuator"  # the passive bend module
    problems = six_dof_problems(compile_assembly(doc))
    assert any("7 actuated joints" in r for _, r in problems)


def test_redundant_leg_fails() -> None:
    doc = thesis_assembly()
    doc["legs"][2]["parts"].insert(1, {"type": "roll", "axis": "+x"})
    robot = compile_assembly(doc)
    assert mobility(robot) == 7
    assert any("redundant" in r for _, r in six_dof_problems(robot))


def test_degenerate_leg_axis_through_sphere_centre() -> None:
    # Elbow axis along the last link: it passes through the sphere centre and
    # adds no freedom (the 'D' direction of section 3.2): rank 5.
    doc = thesis_assembly()
    doc["legs"][0]["parts"][5]["axis"] = "+x"
    robot = compile_assembly(doc)
    assert mobility(robot) == 6  # counting alone misses it
    assert leg_rank(robot, 0) == 5
    assert leg_rank(robot, 1) == 6
    problems = dict(six_dof_problems(robot))
    assert "rank 5 < 6" in problems["legs[0].dyads"]


def test_leg_screws_match_finite_differences() -> None:
    # Column j of the screw matrix is the spatial twist (v, w) of joint j; the
    # leg end moves with v + w x p: compare with central differences of eq. 4.8.
    rng = np.random.default_rng(3)
    for robot in (thesis_robot(), section44_robot()):
        for i in range(robot.n_legs):
            q = rng.uniform(-1, 1, len(robot.legs[i].dyads))
            S = leg_screws(robot, i, q)
            p = robot.leg_end_position(i, q)
            h = 1e-6
            for j in range(len(q)):
                dq = np.zeros_like(q)
                dq[j] = h
                fd = (robot.leg_end_position(i, q + dq) - robot.leg_end_position(i, q - dq)) / (
                    2 * h
                )
                v, w = S[:3, j], S[3:, j]
                assert np.allclose(v + np.cross(w, p), fd, atol=1e-6)
            # the three sphere rotations do not move the centre
            for k in range(3):
                v, w = S[:3, len(q) + k], S[3:, len(q) + k]
                assert np.allclose(v + np.cross(w, p), 0.0, atol=1e-9)


# ------------------------------------------------------------ bad assemblies
@pytest.mark.parametrize(
    ("mutate", "path"),
    [
        (
            lambda d: d["legs"][0]["parts"].__setitem__(
                2, {"type": "connector", "rotations": [["x", 45]]}
            ),
            "legs[0].parts[2].rotations[0]",
        ),
        (lambda d: d["legs"][1]["parts"].pop(), "legs[1].parts"),
        (
            lambda d: d["legs"][1]["parts"].append({"type": "link", "length": 1.0}),
            "legs[1].parts[8]",
        ),
        (
            lambda d: d["legs"][2]["parts"].__setitem__(0, {"type": "gripper"}),
            "legs[2].parts[0].type",
        ),
        (
            lambda d: d["legs"][0]["parts"][1].__setitem__("length", float("nan")),
            "legs[0].parts[1].length",
        ),
        (lambda d: d["legs"][0]["parts"][0].__setitem__("axis", "+w"), "legs[0].parts[0].axis"),
        (lambda d: d["legs"][0].__setitem__("mount", {"radius": 1.0}), "legs[0].mount"),
        (
            lambda d: d["platform"]["sockets"].__setitem__("azimuths_deg", [0.0, 120.0]),
            "platform.sockets.azimuths_deg",
        ),
        (lambda d: d.__setitem__("format", "parcal.robot/1"), "format"),
        (lambda d: d["legs"].pop(), "legs"),
    ],
)
def test_bad_assembly_names_the_field(mutate, path: str) -> None:
    doc = thesis_assembly()
    mutate(doc)
    with pytest.raises(AssemblyError) as exc:
        compile_assembly(doc)
    assert exc.value.path == path
    assert str(exc.value).startswith(path + ": ")


# --------------------------------------------------------- section 4.4 robot
def test_section44_data_file_is_the_compiled_assembly() -> None:
    text = resources.files("kinematics").joinpath("data", "section44_robot.json").read_text()
    compiled = compile_assembly(section44_assembly())
    assert json.loads(text) == json.loads(json.dumps(compiled.to_dict()))
    assert _dump(section44_robot()) == _dump(compiled)
    validate_robot_document(section44_robot().to_dict())


def test_section44_geometry_as_printed() -> None:
    r = section44_robot()
    # Leg bases on a 410 mm circle at 80 mm, the first dyad frame 90 mm further out.
    for i, az in enumerate((120.0, 0.0, 240.0)):
        T1 = r.legs[i].dyads[0].T0
        a = math.radians(az)
        assert np.allclose(T1[:3, 3], [500 * math.cos(a), 500 * math.sin(a), 80.0], atol=1e-12)
        # joint 1 axis is horizontal and radial, its link points up
        assert np.allclose(T1[:3, 2], [-math.cos(a), -math.sin(a), 0.0], atol=1e-15)
        assert np.allclose(T1[:3, 0], [0, 0, 1], atol=1e-15)
        assert np.allclose(r.platform_points[i], [410 * math.cos(a), 410 * math.sin(a), 0.0])
        assert np.array_equal(r.legs[i].leg_end, [330.0, 0.0, 0.0])
        assert np.array_equal(r.legs[i].dyads[1].T0[:3, 3], [330.0, 0.0, 0.0])
        assert np.array_equal(r.legs[i].dyads[2].T0[:3, 3], [0.0, 0.0, 0.0])
        # every T0 is a rigid transform (the restored signs give det +1)
        for d in r.legs[i].dyads:
            assert se3.check_transform(d.T0, tol=1e-12) is None
    assert [d.actuated for d in r.legs[0].dyads] == [True, False, True]


def test_section44_is_revolute_pointer() -> None:
    # Axes 1, 2 intersect (shoulder, the r of eq. 4.29) and 2, 3 intersect (elbow
    # pointer); axis 2 runs along the first link; axis 3 misses the sphere centre.
    r = section44_robot()
    q = np.array([0.3, -0.7, 1.1])
    for i in range(3):
        T = r.leg_chain(i, q)
        o = T[:, :3, 3]
        z = T[:, :3, 2]
        assert np.allclose(np.cross(o[1] - o[0], z[0]) @ z[1], 0.0, atol=1e-9)  # coplanar
        assert np.allclose(np.cross(z[1], o[1] - o[0]), 0.0, atol=1e-9)  # axis 2 through o0
        assert np.allclose(o[2], o[1], atol=1e-12)
        p = r.leg_end_position(i, q)
        assert np.linalg.norm(np.cross(z[2], p - o[2])) > 100.0


def test_section44_symmetric_home_pose() -> None:
    # With q1 = q2 = 0 the elbow swings the last link in the radial plane: the
    # platform parallel to B at h = 80 + 330 + sqrt(330^2 - 90^2) is reached by
    # every leg with the same elbow angle (a physically consistent home pose).
    r = section44_robot()
    h = 80.0 + 330.0 + math.sqrt(330.0**2 - 90.0**2)
    angles = []
    for i in range(3):
        target = r.platform_points[i] + [0.0, 0.0, h]
        radial = target[:2] / np.linalg.norm(target[:2])

        def excess(q3: float, i: int = i, radial: np.ndarray = radial) -> float:
            p = r.leg_end_position(i, np.array([0.0, 0.0, q3]))
            return float(p[:2] @ radial - 410.0)

        q3 = brentq(excess, math.pi / 2, math.pi, xtol=1e-15)
        p = r.leg_end_position(i, np.array([0.0, 0.0, q3]))
        assert np.allclose(p, target, atol=1e-9)
        angles.append(q3)
    assert np.allclose(angles, angles[0], atol=1e-8)


# ------------------------------------------- compiler vs pytransform3d chain
_AXIS_NAMES = ["+x", "-x", "+y", "-y", "+z", "-z"]
_part = st.one_of(
    st.builds(
        lambda length, along: {"type": "link", "length": length, "along": along},
        st.floats(0, 500, allow_nan=False),
        st.sampled_from(_AXIS_NAMES),
    ),
    st.builds(
        lambda rots: {"type": "connector", "rotations": rots},
        st.lists(
            st.tuples(st.sampled_from("xyz"), st.sampled_from([-90, 90, 180, 270])).map(list),
            min_size=1,
            max_size=3,
        ),
    ),
    st.builds(
        lambda kind, axis: {"type": kind, "axis": axis},
        st.sampled_from(["revolute-actuator", "prismatic-actuator", "bend", "roll"]),
        st.sampled_from(_AXIS_NAMES),
    ),
)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(_part, min_size=1, max_size=8),
    st.floats(-180, 180, allow_nan=False),
    st.integers(0, 2**31),
)
def test_compiled_leg_matches_an_independent_chain(parts: list, az: float, seed: int) -> None:
    """Leg end of the compiled dyads == the parts composed one by one with pytransform3d."""
    from pytransform3d.rotations import active_matrix_from_angle, matrix_from_axis_angle
    from pytransform3d.transformations import transform_from

    parts = [{"type": "revolute-actuator", "axis": "+z"}, *parts, {"type": "spherical"}]
    doc = thesis_assembly()
    doc["legs"][0]["parts"] = parts
    doc["legs"][0]["mount"] = {"azimuth_deg": az, "radius": 300.0, "height": 20.0}
    robot = compile_assembly(doc)
    n = sum(p["type"] not in ("link", "connector", "spherical") for p in parts)
    assert len(robot.legs[0].dyads) == n
    q = np.random.default_rng(seed).uniform(-2, 2, n)

    a = math.radians(az)
    T = transform_from(active_matrix_from_angle(2, a), [300 * math.cos(a), 300 * math.sin(a), 20.0])
    k = 0
    for p in parts[:-1]:
        if p["type"] == "link":
            T = T @ transform_from(np.eye(3), p["length"] * axis_of(p["along"]))
        elif p["type"] == "connector":
            for ax, deg in p["rotations"]:
                T = T @ transform_from(
                    active_matrix_from_angle("xyz".index(ax), math.radians(deg)), np.zeros(3)
                )
        elif p["type"] == "prismatic-actuator":
            T = T @ transform_from(np.eye(3), q[k] * axis_of(p["axis"]))
            k += 1
        else:
            R = matrix_from_axis_angle(np.r_[axis_of(p["axis"]), q[k]])
            T = T @ transform_from(R, np.zeros(3))
            k += 1
    assert np.allclose(robot.leg_end_position(0, q), T[:3, 3], atol=1e-9)


def axis_of(spec: str) -> np.ndarray:
    v = np.zeros(3)
    v["xyz".index(spec[1])] = -1.0 if spec[0] == "-" else 1.0
    return v


def test_section44_uses_closed_form_ik_and_fk_round_trip() -> None:
    from kinematics.fk import forward
    from kinematics.ik import inverse, leg_method

    r = section44_robot()
    assert [leg_method(r, i)[0] for i in range(3)] == ["closed-form"] * 3
    h = 80.0 + 330.0 + math.sqrt(330.0**2 - 90.0**2)
    T = se3.make_transform(se3.exp_so3([0.05, -0.05, 0.1]), [20.0, -10.0, h - 60.0])[None]
    ik = inverse(r, T)
    assert ik.valid[0].sum() >= 1
    for s in np.flatnonzero(ik.valid[0]):
        q = ik.q[0, s]
        assert np.allclose(
            r.leg_end_positions(q), se3.transform_points(T[0], r.platform_points), atol=1e-8
        )
    q = ik.q[0, np.flatnonzero(ik.valid[0])[0]]
    fk = forward(r, q[r.actuated_mask][None], q_passive0=q[r.passive_mask][None])
    assert fk.converged[0]
    assert np.allclose(fk.T_base_platform[0], T[0], atol=1e-8)


def test_section44_home_pose_is_an_fk_singularity() -> None:
    # At the symmetric home pose, turning the three passive roll joints by the
    # same small angle moves the leg ends like a rotation of the platform about
    # z: the leg-end distances change only to second order (a singular passive
    # Jacobian, eqs. 4.16-4.19). docs/modules.md warns about it.
    r = section44_robot()
    q3 = 2.8653660389157807
    base = np.array([0.0, 0.0, q3] * 3)
    d0 = np.linalg.norm(np.diff(r.leg_end_positions(base)[[0, 1, 2, 0]], axis=0), axis=1)
    for eps in (1e-3, 1e-4):
        q = base.copy()
        q[[1, 4, 7]] = eps
        d = np.linalg.norm(np.diff(r.leg_end_positions(q)[[0, 1, 2, 0]], axis=0), axis=1)
        assert np.abs(d - d0).max() < 100.0 * eps**2  # no first-order change
    q = base.copy()
    q[1] = 1e-4  # one roll joint alone does change them to first order
    d = np.linalg.norm(np.diff(r.leg_end_positions(q)[[0, 1, 2, 0]], axis=0), axis=1)
    assert np.abs(d - d0).max() > 1e-3


_json_values = json_values(10**400)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(node_paths(thesis_assembly())), _json_values)
def test_fuzzed_assemblies_never_crash(path: tuple[Any, ...], value: Any) -> None:
    """Any node replaced by any JSON value: a Robot or an AssemblyError naming a field."""
    doc = replaced(thesis_assembly(), path, value)
    try:
        robot = compile_assembly(doc)
    except AssemblyError as exc:
        assert exc.path and exc.reason
    else:
        assert robot.n_legs == 3
