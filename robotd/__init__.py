"""robotd: on-robot state estimation for four-wheeled robots (KF/UKF over wheel encoders)."""

__version__ = "0.1.0"
