"""A protocol-level UR e-Series (UR3e) controller simulator for the real ur_rtde library.

``ControllerSimulator(host, ...)`` serves RTDE (30004), dashboard (29999), script (30003) and a
Robotiq gripper socket (63352) on one loopback address; ``teleop sim ur --host ...`` (or
``python -m teleop.sim.ur``) runs one as a process. See docs/ur-simulator.md.
"""

from teleop.sim.ur.server import ControllerSimulator

__all__ = ["ControllerSimulator"]
