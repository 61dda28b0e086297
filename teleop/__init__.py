"""teleop: real-time hands-free teleoperation of two UR e-Series arms from Leap Motion hands."""

__version__ = "0.1.0"
