"""Dashboard server replies (port 29999): one ``\\n``-terminated line per command.

Exact strings matter where ur_rtde checks them (``Stopped``, ``Protective stop releasing``,
``Loading program:``, ``true``). Sim-only fault injection and inspection commands start with
``sim`` (see docs/ur-simulator.md):

* ``sim protective stop``            -> ``Protective stop raised``
* ``sim gripper object <pos>|none``  -> ``Gripper object at <pos>`` / ``Gripper object removed``
* ``sim remote control on|off``      -> ``Remote control on`` / ``Remote control off``
* ``sim state``                      -> one JSON object with the controller state
* ``sim drop command <id>|none``     -> ``Dropping command <id>`` / ``Dropping no commands``:
  RTDE input packages carrying command ``<id>`` (e.g. 31, triggerProtectiveStop) are dropped
  on arrival, so the ur_rtde call that sent it blocks until its own timeout
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from teleop.sim.ur.controller import (
    ROBOT_MODE_NAMES,
    RUNTIME_PAUSED,
    RUNTIME_PLAYING,
    SAFETY_PROTECTIVE_STOP,
    Controller,
)
from teleop.sim.ur.robotiq import RobotiqGripperModel

BANNER = "Connected: Universal Robots Dashboard Server"
CONTROLLER_VERSION = (5, 15, 0, 114071)
POLYSCOPE_VERSION = "URSoftware 5.15.0.114071 (Dec 05 2023)"
SERIAL_NUMBER = "20235300001"
SAFETY_MODE_NAMES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
}


@dataclass(slots=True)
class DashboardContext:
    """What dashboard commands read and change (the server holds its lock while replying)."""

    controller: Controller
    gripper: RobotiqGripperModel
    remote_control: bool = True
    loaded_program: str = ""
    loaded_installation: str = "default.installation"
    dropped_commands: set[int] = field(default_factory=set)


def reply(command: str, ctx: DashboardContext) -> tuple[str, bool]:
    """The reply line (without newline) and whether to close the connection afterwards."""
    text = command.strip()
    low = text.lower()
    ctl = ctx.controller
    st = ctl.state
    if low == "polyscopeversion":
        return POLYSCOPE_VERSION, False
    if low == "get serial number":
        return SERIAL_NUMBER, False
    if low == "get robot model":
        return "UR3", False
    if low == "is in remote control":
        return ("true" if ctx.remote_control else "false"), False
    if low == "robotmode":
        return f"Robotmode: {ROBOT_MODE_NAMES.get(st.robot_mode, 'RUNNING')}", False
    if low == "safetystatus":
        return f"Safetystatus: {SAFETY_MODE_NAMES.get(st.safety_mode, 'FAULT')}", False
    if low == "safetymode":
        return f"Safetymode: {SAFETY_MODE_NAMES.get(st.safety_mode, 'FAULT')}", False
    if low == "running":
        running = st.runtime_state == RUNTIME_PLAYING
        return f"Program running: {'true' if running else 'false'}", False
    if low == "programstate":
        # PolyScope names the loaded program; a script sent to the script port has none.
        name = ctx.loaded_program or "<unnamed>"
        if st.runtime_state == RUNTIME_PLAYING:
            return f"PLAYING {name}", False
        if st.runtime_state == RUNTIME_PAUSED:
            return f"PAUSED {name}", False
        return f"STOPPED {name}", False
    if low == "stop":
        ctl.stop_program("dashboard stop")
        return "Stopped", False
    if low == "play":
        if ctl.play_program():
            return "Starting program", False
        return "Failed to execute: play", False
    if low == "pause":
        ctl.pause_program()
        return "Pausing program", False
    if low == "unlock protective stop":
        ctl.unlock_protective_stop()
        return "Protective stop releasing", False
    if low.startswith("load installation ") and len(text) > 18:
        ctx.loaded_installation = text[18:].strip()
        return f"Loading installation: {ctx.loaded_installation}", False
    if low.startswith("load ") and len(text) > 5:
        ctx.loaded_program = text[5:].strip()
        return f"Loading program: {ctx.loaded_program}", False
    if low == "get loaded program":
        if ctx.loaded_program:
            return f"Loaded program: {ctx.loaded_program}", False
        return "No program loaded", False
    if low == "isprogramsaved":
        # Nothing edits programs here, so the loaded one is always saved. ur_rtde looks for
        # "True" in the reply.
        return f"True {ctx.loaded_program or '<unnamed>'}", False
    if low == "power on":
        ctl.power_on()
        return "Powering on", False
    if low == "power off":
        ctl.power_off()
        return "Powering off", False
    if low == "brake release":
        ctl.brake_release()
        return "Brake releasing", False
    if low == "close popup":
        return "closing popup", False
    if low == "close safety popup":
        return "closing safety popup", False
    if low.startswith("popup "):
        return "showing popup", False
    if low.startswith("addtolog "):
        return "Added log message", False
    if low == "restart safety":
        ctl.unlock_protective_stop()
        return "Restarting safety", False
    if low == "quit":
        return "Disconnected", True
    if low == "shutdown":
        return "Shutting down", False
    if low.startswith("sim "):
        return _sim_command(text, low, ctx), False
    return f"could not understand: '{text}'", False


def _sim_command(text: str, low: str, ctx: DashboardContext) -> str:
    ctl = ctx.controller
    st = ctl.state
    words = low.split()
    if low == "sim protective stop":
        ctl.protective_stop("sim protective stop (dashboard fault injection)")
        return "Protective stop raised"
    if words[:3] == ["sim", "gripper", "object"] and len(words) == 4:
        if words[3] == "none":
            ctx.gripper.object_at = None
            return "Gripper object removed"
        try:
            position = int(words[3])
        except ValueError:
            return f"could not understand: '{text}'"
        ctx.gripper.object_at = position
        return f"Gripper object at {position}"
    if words[:3] == ["sim", "remote", "control"] and len(words) == 4 and words[3] in ("on", "off"):
        ctx.remote_control = words[3] == "on"
        return f"Remote control {words[3]}"
    if words[:3] == ["sim", "drop", "command"] and len(words) == 4:
        if words[3] == "none":
            ctx.dropped_commands.clear()
            return "Dropping no commands"
        try:
            ctx.dropped_commands.add(int(words[3]))
        except ValueError:
            return f"could not understand: '{text}'"
        return f"Dropping command {int(words[3])}"
    if low == "sim state":
        state = {
            "q": [round(float(v), 6) for v in st.q],
            "tcp": [round(v, 6) for v in ctl.tcp_pose()],
            "mode": st.mode,
            "runtime_state": st.runtime_state,
            "safety_mode": st.safety_mode,
            "protective_stop": st.safety_mode == SAFETY_PROTECTIVE_STOP,
            "watchdog_hz": st.watchdog_hz,
            "robot_mode": st.robot_mode,
            "active_tcp": list(ctl.active_tcp),
            "tool_digital_outputs": st.tool_do,
            "gripper_position": round(ctx.gripper.position, 1),
        }
        return json.dumps(state, separators=(",", ":"))
    return f"could not understand: '{text}'"
