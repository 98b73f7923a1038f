"""Model pushes to the controller simulator: ACK, effect on the tool pose, rejections."""

from __future__ import annotations

import time

import numpy as np
import pytest

from devices.powercube import app_protocol as ap
from devices.powercube import codec
from devices.powercube.bitrate import message_bits
from devices.powercube.controller_sim import rigid_fit, tool_pose
from devices.powercube.sim import simulated_link, thesis_true_robot
from kinematics.examples import thesis_robot
from kinematics.robot import Dyad, with_T0


def _oracle_tool(robot, q):
    """Tool pose by kinematics.fk.forward_sensor (an independent rigid fit)."""
    fk = pytest.importorskip("kinematics.fk")
    T_BA = fk.forward_sensor(robot, q[None]).T_base_platform[0]
    return robot.T_world_base @ T_BA @ robot.T_platform_tool


def test_rigid_fit_matches_scipy_kabsch() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    P = rng.normal(0, 100, (5, 3))
    R = Rotation.random(random_state=4)
    t = rng.normal(0, 50, 3)
    Q = R.apply(P) + t + rng.normal(0, 0.1, P.shape)
    T, rms = rigid_fit(P, Q)
    R_ref, _ = Rotation.align_vectors(Q - Q.mean(0), P - P.mean(0))
    np.testing.assert_allclose(T[:3, :3], R_ref.as_matrix(), atol=1e-10)
    assert 0.0 < rms < 0.3
    T_exact, rms0 = rigid_fit(P, R.apply(P) + t)
    np.testing.assert_allclose(T_exact[:3, 3], t, atol=1e-9)
    assert rms0 < 1e-9


def test_thesis_model_push_at_1mbit_is_acked_and_moves_the_tool() -> None:
    true = thesis_true_robot()
    with simulated_link(bitrate=1_000_000) as link:
        gw, ctl = link.gateway, link.controller
        assert gw.connect() == [1, 2, 3, 4, 5, 6]
        q = gw.read_joints()
        before = gw.query_tool()
        nominal = thesis_robot()
        np.testing.assert_allclose(before, _oracle_tool(nominal, q), atol=1e-6)
        t0 = time.time()
        out = gw.push_model(true, "cal-1", transfer_id=11, timeout=30.0, retries=2)
        elapsed = time.time() - t0
        assert out.status == "verified", out.detail
        assert out.attempts == 1 and out.nack_reason is None
        blob = codec.encode(true, "cal-1")
        assert out.active_hash == out.model_hash == codec.model_hash(blob).hex()
        active = gw.query_active()
        assert (active.transfer_id, active.hash, active.version) == (11, out.model_hash, "cal-1")
        after = gw.query_tool()
        # The controller now predicts with the pushed model: same joints, the true geometry.
        np.testing.assert_allclose(after, _oracle_tool(true, gw.read_joints()), atol=1e-6)
        assert np.linalg.norm(after[:3, 3] - before[:3, 3]) > 1.0  # mm: the errors are visible
        # Timing is realistic: the push cannot beat the wire (frames x bits / bit rate).
        frames = link.gateway_bus.sent_frames
        assert frames >= len(blob) / 7
        bits_lower = frames * message_bits_min()
        assert elapsed >= bits_lower / 1_000_000
        assert ctl.stats.activations == 1


def message_bits_min() -> int:
    """Fewest bits any frame of the push can have (an FC frame of 3 bytes, no stuffing)."""
    return 47 + 8 * 3


def test_bus_time_lower_bound_holds_at_250k() -> None:
    with simulated_link(bitrate=250_000) as link:
        link.gateway_bus.sent_messages = []
        t0 = time.time()
        out = link.gateway.push_model(thesis_robot(), "v", transfer_id=3)
        elapsed = time.time() - t0
        assert out.status == "verified"
        bits = sum(message_bits(m) for m in link.gateway_bus.sent_messages)
        assert elapsed >= bits / 250_000


def _frame_error(robot, leg, dyad, M):
    T0s = [leg_.T0s.copy() for leg_ in robot.legs]
    T0s[leg][dyad] = T0s[leg][dyad] @ M
    return with_T0(robot, T0s)


@pytest.mark.parametrize(
    ("make_bad", "reason", "needle"),
    [
        (
            lambda r: _frame_error(r, 1, 2, np.diag([1.0, 1.0, 1.001, 1.0])),
            "NOT_SE3",
            "legs[1].dyads[2].T0",
        ),
        (
            lambda r: r.replace(
                legs=(
                    r.legs[0].__class__(
                        dyads=(
                            r.legs[0].dyads[0],
                            Dyad(
                                r.legs[0].dyads[1].T0,
                                r.legs[0].dyads[1].twist,
                                actuated=True,
                            ),
                            r.legs[0].dyads[2],
                        ),
                        leg_end=r.legs[0].leg_end,
                    ),
                    *r.legs[1:],
                )
            ),
            "MODULE_COUNT",
            "7 actuated joints",
        ),
        (
            lambda r: r.replace(platform_points=r.platform_points * np.array([1, 1, np.nan])),
            "NON_FINITE",
            "platform_points",
        ),
        (
            lambda r: _frame_error(r, 0, 0, np.eye(4)).replace(
                legs=(
                    r.legs[0].__class__(
                        dyads=(
                            Dyad(r.legs[0].dyads[0].T0, np.array([0, 0, 0, 0, 0, 2.0]), True),
                            *r.legs[0].dyads[1:],
                        ),
                        leg_end=r.legs[0].leg_end,
                    ),
                    *r.legs[1:],
                )
            ),
            "BAD_TWIST",
            "legs[0].dyads[0].twist",
        ),
        (
            lambda r: r.replace(legs=r.legs[:2], platform_points=r.platform_points[:2]),
            "MODULE_COUNT",
            "4 actuated",
        ),
    ],
)
def test_rejected_model_keeps_previous_active(make_bad, reason, needle) -> None:
    with simulated_link() as link:
        gw = link.gateway
        good = thesis_true_robot()
        assert gw.push_model(good, "good", transfer_id=1).status == "verified"
        active_before = gw.query_active()
        tool_before = gw.query_tool()
        out = gw.push_model(make_bad(good), "bad", transfer_id=2)
        assert out.status == "rejected"
        assert out.nack_reason == reason
        assert needle in out.detail
        assert gw.query_active() == active_before
        np.testing.assert_array_equal(gw.query_tool(), tool_before)
        assert link.controller.stats.activations == 1
        # A final NACK is remembered: the same transfer again gets the same answer.
        again = gw.push_model(make_bad(good), "bad", transfer_id=2)
        assert (again.status, again.nack_reason) == ("rejected", reason)


def test_retry_with_same_transfer_id_is_idempotent() -> None:
    with simulated_link() as link:
        gw, ctl = link.gateway, link.controller
        m = thesis_true_robot()
        first = gw.push_model(m, "v1", transfer_id=77)
        second = gw.push_model(m, "v1", transfer_id=77)
        assert first.status == second.status == "verified"
        assert second.active_hash == first.active_hash
        assert ctl.stats.activations == 1  # the retry did not activate twice
        other = gw.push_model(thesis_robot(), "v2", transfer_id=77)
        assert other.status == "rejected" and other.nack_reason == "TRANSFER_ID_REUSED"
        assert gw.query_active().hash == first.active_hash


def test_controller_refuses_blob_whose_hash_does_not_match() -> None:
    """Bypass the gateway: announce one hash, send a different (valid) model."""
    with simulated_link() as link:
        ctl = link.controller
        m = thesis_true_robot()
        good = codec.encode(m, "a")
        other = codec.encode(m.replace(platform_points=m.platform_points + 0.5), "a")
        assert len(good) == len(other)
        before = ctl.active.hash
        begin = ap.BEGIN.pack(5, len(good), codec.model_hash(good)) + ap.text("a")
        assert ctl._handle(ap.MsgType.BEGIN, 1, begin) is not None
        ctl._handle(ap.MsgType.CHUNK, 5, ap.CHUNK.pack(0) + other)
        rep = ctl._handle(ap.MsgType.COMMIT, 2, ap.TRANSFER.pack(5))
        assert rep is not None
        mtype, _, body = ap.unpack(rep)
        assert mtype == ap.MsgType.NACK and body[4] == ap.Nack.HASH_MISMATCH
        assert ctl.active.hash == before and ctl.activation_log == []


def test_push_failure_is_reported_not_raised() -> None:
    """The controller is gone: the outcome is a clear failure at the deadline."""
    with simulated_link(gateway_kwargs={"reply_timeout": 0.02}) as link:
        link.controller.stop()
        t0 = time.monotonic()
        out = link.gateway.push_model(thesis_robot(), "v", transfer_id=9, timeout=1.0)
        elapsed = time.monotonic() - t0
        assert 0.9 < elapsed < 30.0  # it used its deadline (the bound is generous: busy hosts)
        assert out.status == "failed" and out.attempts >= 1
        assert "no reply to BEGIN" in out.detail and "tries" in out.detail
        assert "the active model is unknown" in out.detail
        # with a cap on the tries of each request, the attempts restart with BEGIN
        link.gateway.request_tries = 2
        capped = link.gateway.push_model(thesis_robot(), "v", transfer_id=9, timeout=1.0, retries=1)
        assert capped.status == "failed" and capped.attempts == 2


def test_push_rejects_bad_arguments() -> None:
    with simulated_link() as link:
        with pytest.raises(ValueError, match="transfer_id"):
            link.gateway.push_model(thesis_robot(), "v", transfer_id=-1)
        bad_row = _frame_error(thesis_robot(), 0, 0, np.eye(4))
        bad_row.legs[0].dyads[0].T0[3, 0] = 1e-3
        with pytest.raises(codec.CodecError, match=r"legs\[0\]\.dyads\[0\]\.T0"):
            link.gateway.push_model(bad_row, "v", transfer_id=1)


def test_tool_pose_of_controller_equals_model_prediction_after_motion() -> None:
    true = thesis_true_robot()
    with simulated_link() as link:
        gw = link.gateway
        gw.connect()
        assert gw.push_model(true, "cal", transfer_id=1).status == "verified"
        q_act = gw.read_actuated() + 0.05
        gw.move_to(q_act)
        q = gw.read_joints()
        np.testing.assert_allclose(q[true.actuated_mask], q_act, atol=1e-6)
        np.testing.assert_allclose(gw.query_tool(), tool_pose(true, q), atol=1e-9)
        np.testing.assert_allclose(gw.query_tool(), _oracle_tool(true, q), atol=1e-6)


def test_isotp_ids_must_avoid_the_module_ranges() -> None:
    import can as _can

    from devices.powercube.gateway import Gateway

    bus = _can.Bus(interface="virtual", channel="ids-test")
    try:
        with pytest.raises(ValueError, match="txid: 0x0C1"):
            Gateway(bus, txid=0x0C1)
        with pytest.raises(ValueError, match="rxid: 0x100"):
            Gateway(bus, rxid=0x100)
    finally:
        bus.shutdown()


def test_lost_ack_then_retried_commit_activates_once() -> None:
    """The controller activates and its ACK is lost: the gateway resends COMMIT (same
    request id) within the deadline and gets the remembered ACK; no second activation."""
    with simulated_link() as link:
        gw, ctl = link.gateway, link.controller
        handle = ctl._handle
        dropped: list[int] = []

        def lossy_handle(mtype: ap.MsgType, ident: int, body: bytes) -> bytes | None:
            out = handle(mtype, ident, body)
            if mtype == ap.MsgType.COMMIT and not dropped and ctl.stats.activations == 1:
                dropped.append(ident)
                return None  # the ACK of the activating COMMIT never reaches the gateway
            return out

        ctl._handle = lossy_handle  # type: ignore[method-assign]
        m = thesis_true_robot()
        out = gw.push_model(m, "v1", transfer_id=31, timeout=30.0)
        assert dropped, "the ACK was not dropped"
        assert out.status == "verified" and out.detail == "ACK", out
        assert out.active_hash == codec.model_hash(codec.encode(m, "v1")).hex()
        assert ctl.stats.activations == 1 and len(ctl.activation_log) == 1


def test_slow_controller_replies_are_waited_for_within_the_deadline() -> None:
    """A READ_ENCODERS that takes 0.6 s on a busy controller (the demo's flake: 4 x 100 ms
    were given up on) is answered: the request is resent with growing timeouts and the late
    reply to the first copy counts."""
    with simulated_link() as link:
        gw, ctl = link.gateway, link.controller
        gw.connect()
        slow = ctl.joint_values

        def busy() -> np.ndarray:
            time.sleep(0.6)
            return slow()

        ctl.joint_values = busy  # type: ignore[method-assign]
        q = gw.read_encoders()
        assert q.shape == (3,) and np.isfinite(q).all()

        # and beyond an (injected) deadline it is a clear timeout naming the tries
        def very_busy() -> np.ndarray:
            time.sleep(3.0)
            return slow()

        ctl.joint_values = very_busy  # type: ignore[method-assign]
        from devices.powercube.gateway import ControllerTimeout

        with (
            pytest.raises(ControllerTimeout, match=r"no reply to READ_ENCODERS within .* tries"),
            gw.deadline(0.5),
        ):
            gw.read_encoders()


def test_before_request_sees_every_controller_request_and_can_stop_the_commit() -> None:
    """The public hook runs before each controller request; raising stops it unsent
    (a deployment worker that lost its lease never sends the COMMIT)."""
    true = thesis_true_robot()
    with simulated_link(bitrate=1_000_000) as link:
        gw, ctl = link.gateway, link.controller
        seen: list[ap.MsgType] = []
        gw.before_request = seen.append
        before = gw.query_active()
        assert seen == [ap.MsgType.QUERY_ACTIVE]

        class Stop(RuntimeError):
            pass

        def stop_at_commit(mtype: ap.MsgType) -> None:
            seen.append(mtype)
            if mtype == ap.MsgType.COMMIT:
                raise Stop("lease lost")

        gw.before_request = stop_at_commit
        with pytest.raises(Stop):
            gw.push_model(true, "cal-x", transfer_id=21, timeout=30.0, retries=0)
        assert seen[1] == ap.MsgType.BEGIN and seen[-1] == ap.MsgType.COMMIT
        assert ctl.stats.activations == 0
        gw.before_request = None
        assert gw.query_active().hash == before.hash  # nothing was activated
