"""Eqs. 11-17: closed forms for the paper robot and another geometry, round trips, mobility."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.config import GeometryConfig, load
from robotd.errors import ConfigError
from robotd.kinematics import Kinematics, Wheel


def closed_form(r: float, a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """H (eq. 17) and the eq. 16 forward matrix for wheels FL, FR, RR, RL at (+-a, +-b)."""
    H = np.array([[1 / r, 0, -b / r], [1 / r, 0, b / r], [1 / r, 0, b / r], [1 / r, 0, -b / r]])
    yaw = r * b / (4 * (a * a + b * b))
    forward = np.array([[r / 4] * 4, [0.0] * 4, [-yaw, yaw, yaw, -yaw]])
    return H, forward


@pytest.mark.parametrize(
    "geom",
    [
        GeometryConfig(),  # the paper's robot
        GeometryConfig(wheel_radius_m=0.1, track_m=0.6, wheelbase_m=0.9),
    ],
)
def test_closed_form_matrices(geom: GeometryConfig) -> None:
    kin = Kinematics.from_geometry(geom)
    a, b, r = geom.wheelbase_m / 2, geom.track_m / 2, geom.wheel_radius_m
    H, forward = closed_form(r, a, b)
    np.testing.assert_allclose(kin.H, H, rtol=0, atol=1e-12)
    np.testing.assert_allclose(kin.forward, forward, rtol=0, atol=1e-14)
    assert kin.A.shape == (8, 3) and kin.B.shape == (8, 4)
    np.testing.assert_allclose(kin.J2, r * np.eye(4))
    np.testing.assert_allclose(kin.C1, [[0, 1, a], [0, 1, a], [0, 1, -a], [0, 1, -a]], atol=1e-15)
    assert kin.mobility == 1


def test_paper_defaults_numbers() -> None:
    kin = Kinematics.from_geometry(load().geometry)
    # 6.54 rad/s on every wheel: vx = r * phi, no yaw
    xi = kin.body_from_wheels([6.54] * 4)
    np.testing.assert_allclose(xi, [0.033 * 6.54, 0, 0], atol=1e-15)


def test_round_trip_on_observable_subspace() -> None:
    kin = Kinematics.from_geometry(
        GeometryConfig(wheel_radius_m=0.05, track_m=0.3, wheelbase_m=0.2)
    )
    rng = np.random.default_rng(1)
    xi = rng.normal(size=(50, 3))
    xi[:, 1] = 0.0  # vy is not seen by the wheels
    back = kin.body_from_wheels(kin.wheels_from_body(xi))
    a2b2 = 0.1**2 + 0.15**2
    np.testing.assert_allclose(back[:, 0], xi[:, 0], atol=1e-12)
    np.testing.assert_allclose(back[:, 1], 0.0, atol=1e-12)
    # the yaw rate comes back attenuated by b^2 / (a^2 + b^2) (skid-steer pseudo-inverse)
    np.testing.assert_allclose(back[:, 2], xi[:, 2] * 0.15**2 / a2b2, atol=1e-12)
    # wheel -> body -> wheel keeps the mean wheel speed (the vx channel) exactly
    phi = rng.normal(size=(50, 4))
    again = kin.wheels_from_body(kin.body_from_wheels(phi))
    np.testing.assert_allclose(again.mean(axis=1), phi.mean(axis=1), atol=1e-12)
    # forward @ H is the projector onto the observable subspace scaled on yaw
    np.testing.assert_allclose(kin.forward @ kin.H, np.diag([1, 0, 0.15**2 / a2b2]), atol=1e-12)


def test_general_constructor_omni_like_and_mobility() -> None:
    # a differential-drive pair on the y axis: mobility 2 (rank C1 = 1)
    r = 0.04
    diff = Kinematics.from_wheels([Wheel.at(0, 0.2, r), Wheel.at(0, -0.2, r)], ["L", "R"])
    assert diff.mobility == 2
    np.testing.assert_allclose(diff.body_from_wheels([1.0, 1.0]), [r, 0, 0], atol=1e-15)
    np.testing.assert_allclose(diff.body_from_wheels([-1.0, 1.0]), [0, 0, r / 0.2], atol=1e-15)
    # three wheels at 120 degrees: mobility is 3 - rank C1
    wheels = [
        Wheel(alpha_rad=t, beta_rad=0.0, l_m=0.1, r_m=0.02)
        for t in (0, 2 * math.pi / 3, 4 * math.pi / 3)
    ]
    tri = Kinematics.from_wheels(wheels)
    assert tri.mobility == 3 - np.linalg.matrix_rank(tri.C1)
    # with beta = 0 every wheel rolls radially: J1 rows [cos a, sin a, 0]
    np.testing.assert_allclose(tri.J1[:, 2], 0, atol=1e-15)
    np.testing.assert_allclose(tri.H, tri.J1 / 0.02, atol=1e-12)


def test_six_wheels_from_geometry() -> None:
    geom = GeometryConfig(wheels=("FL", "FR", "MR", "RR", "RL", "ML"))
    kin = Kinematics.from_geometry(geom)
    assert kin.H.shape == (6, 3) and kin.forward.shape == (3, 6)
    phi = kin.wheels_from_body([0.3, 0.0, 0.0])
    np.testing.assert_allclose(phi, 0.3 / geom.wheel_radius_m)


def test_bad_input() -> None:
    with pytest.raises(ConfigError, match=r"geometry\.wheels.*'XX'"):
        Kinematics.from_geometry(GeometryConfig(wheels=("FL", "XX")))
    kin = Kinematics.from_geometry(GeometryConfig())
    with pytest.raises(ValueError, match="4 wheel speeds"):
        kin.body_from_wheels([1.0, 2.0])
    with pytest.raises(ValueError, match=r"\[vx, vy, wz\]"):
        kin.wheels_from_body([1.0, 2.0])
    with pytest.raises(ValueError):
        Kinematics.from_wheels([Wheel(0, 0, 1, 0.0)])
    assert not kin.H.flags.writeable
