"""Formation geometry: SPEC §1 conventions (ENU world, x-forward/y-left/z-up body, R = Rz·Ry·Rx)."""

import numpy as np
import pytest
from cofuse.shared.geometry import node_positions, rotation_matrices, world_offsets


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_yaw_plus_90_turns_right_offset_forward():
    offsets = world_offsets(np.array([[0.0, 0.0], [0.0, -0.5]]), np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(offsets, [[0.0, 0.0], [0.5, 0.0]], atol=1e-15)


def test_2d_ignores_roll_and_pitch():
    body = np.array([[0.0, 0.0], [1.0, 2.0]])
    tilted = world_offsets(body, np.array([0.4, -0.3, 0.7]))
    level = world_offsets(body, np.array([0.0, 0.0, 0.7]))
    np.testing.assert_allclose(tilted, level, atol=0)


def test_rotation_is_rz_ry_rx_product():
    roll, pitch, yaw = 0.3, -0.4, 1.1
    expected = _rz(yaw) @ _ry(pitch) @ _rx(roll)
    np.testing.assert_allclose(rotation_matrices([roll, pitch, yaw]), expected, atol=1e-14)


@pytest.mark.parametrize(
    ("attitude", "body", "world"),
    [
        # roll +90°: the left axis (y) tilts up to z.
        ([np.pi / 2, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
        # pitch +90° (about y, right-handed): forward (x) points down.
        ([0.0, np.pi / 2, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]),
        # a mast (0, 0, 0.5) pitched +90° leans forward along +x.
        ([0.0, np.pi / 2, 0.0], [0.0, 0.0, 0.5], [0.5, 0.0, 0.0]),
        # roll then yaw: the mast rolled +90° lies along −y, then yaw +90° turns it to +x.
        ([np.pi / 2, 0.0, np.pi / 2], [0.0, 0.0, 0.5], [0.5, 0.0, 0.0]),
    ],
)
def test_3d_roll_pitch_cases(attitude, body, world):
    offsets = world_offsets(np.array([[0.0, 0.0, 0.0], body]), np.array(attitude))
    np.testing.assert_allclose(offsets[1], world, atol=1e-15)
    np.testing.assert_allclose(offsets[0], 0.0, atol=0)


def test_batched_shapes_and_node_positions():
    body = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5], [0.2, 0.0, 0.0]])
    attitude = np.random.default_rng(0).uniform(-1, 1, (5, 7, 3))
    offsets = world_offsets(body, attitude)
    assert offsets.shape == (5, 7, 3, 3)
    np.testing.assert_allclose(offsets[2, 3], body @ rotation_matrices(attitude[2, 3]).T, atol=1e-15)
    # Rotations keep lengths.
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=-1), np.broadcast_to(np.linalg.norm(body, axis=-1), (5, 7, 3)))
    host = np.ones((5, 7, 3))
    positions = node_positions(host, offsets)
    np.testing.assert_allclose(positions[..., 0, :], host)
    np.testing.assert_allclose(positions - host[..., None, :], offsets)


def test_bad_shapes_are_clear_errors():
    with pytest.raises(ValueError, match="attitude"):
        world_offsets(np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="body_offsets"):
        world_offsets(np.zeros((2, 4)), np.zeros(3))
