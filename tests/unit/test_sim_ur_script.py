"""The controller simulator's script port: what it runs, what it refuses, and the paths."""

from __future__ import annotations

import numpy as np

from teleop import kinematics as kin
from teleop.sim.ur.controller import (
    ROBOT_MODE_IDLE,
    ROBOT_MODE_POWER_OFF,
    ROBOT_MODE_RUNNING,
    RUNTIME_PLAYING,
    RUNTIME_STOPPED,
    Controller,
)
from teleop.sim.ur.script import Program, ScriptAssembler

CONTROL_SCRIPT = """def rtde_control():
    global reg_offset_int = 0
    global reg_offset_float = 0
    def exec_move_path():
        textmsg("exec_move_path")
        # inject move path
\tsignal_async_progress(0)
\tmovel(p[0.1,0.3,0.2,3.14159,0,0],a=1.2,v=0.25,r=0)
\tsignal_async_progress(1)
\tmovej([-2.1814,-1.6427,1.8923,-1.8204,-1.5708,-0.6106],a=1.4,v=1.05,r=0.01)
    end
end
"""


def _feed(text: str) -> list[Program]:
    programs, _ = ScriptAssembler().feed(text.encode())
    return list(programs)


def test_control_script_path_is_parsed() -> None:
    """The waypoints ur_rtde injects into exec_move_path() become Waypoint entries in order."""
    (program,) = _feed(CONTROL_SCRIPT)
    assert program.is_rtde_control
    path = program.path
    assert [(w.kind, w.is_pose) for w in path] == [("movel", True), ("movej", False)]
    assert path[0].values == (0.1, 0.3, 0.2, 3.14159, 0.0, 0.0)
    assert (path[0].accel, path[0].speed, path[0].blend) == (1.2, 0.25, 0.0)
    assert path[1].blend == 0.01


def test_custom_function_subset_runs_and_anything_else_is_refused() -> None:
    """A sendCustomScriptFunction body of register writes and outputs is runnable; one with a
    statement outside that subset is not, and the statement is named."""
    simple = (
        "def f():\n\twrite_output_integer_register(0 +0, 1)\n"
        '\tset_standard_digital_out(3, True)\n\ttextmsg("x")\n'
        "\twrite_output_integer_register(0 +0, 2)\nend\n"
    )
    (program,) = _feed(simple)
    effects = program.effects
    assert effects is not None
    assert [(e.kind, e.target, e.index, e.value) for e in effects] == [
        ("int_register", "", 0, 1.0),
        ("digital_out", "standard", 3, 1.0),
        ("int_register", "", 0, 2.0),
    ]
    (other,) = _feed("def g():\n\trq_activate_and_wait()\nend\n")
    assert other.effects is None
    assert other.unsupported == "rq_activate_and_wait()"


def _controller() -> Controller:
    ctl = Controller()
    ctl.start_program("rtde_control", 0, 0)
    return ctl


def _command(ctl: Controller, cmd: int, doubles: list[float], now: float) -> float:
    """Put a command in the registers and run cycles until it reports done; the time after."""
    ctl.int_in[0] = cmd
    for i, value in enumerate(doubles):
        ctl.double_in[i] = value
    for _ in range(10_000):
        now += ctl.dt
        ctl.step(now, int(now * 1e9))
        if ctl.int_out.get(0) == 2 or ctl.state.runtime_state != RUNTIME_PLAYING:
            break
    ctl.int_in[0] = 0
    now += ctl.dt
    ctl.step(now, int(now * 1e9))
    return now


def test_unknown_and_unmodelled_commands_stop_the_program() -> None:
    """A command the simulator cannot model (moveUntilContact 51, an unknown id) ends the
    program with a runtime error instead of reporting it done."""
    for cmd in (51, 200):
        ctl = _controller()
        _command(ctl, cmd, [], 1.0)
        assert ctl.state.runtime_state == RUNTIME_STOPPED
        assert ctl.int_out.get(0) != 2


def test_getters_write_the_model_into_the_output_registers() -> None:
    """getForwardKinematics(q, tcp), isJointsWithinSafetyLimits and getTCPOffset after setTcp
    answer from teleop.kinematics."""
    ctl = _controller()
    q = list(kin.HOME_Q)
    tcp = [0.0, 0.0, 0.05, 0.0, 0.0, 0.0]
    now = _command(ctl, 44, q + tcp, 1.0)
    got = [ctl.double_out[i] for i in range(6)]
    want = kin.matrix_to_pose(kin.forward_matrix(q) @ kin.pose_to_matrix(tcp))
    assert np.allclose(got, want, atol=1e-12)
    now = _command(ctl, 37, q, now)
    assert ctl.int_out[1] == 1
    now = _command(ctl, 29, tcp, now)
    now = _command(ctl, 40, [], now)
    assert [ctl.double_out[i] for i in range(6)] == tcp
    assert np.allclose(ctl.tcp_pose(), want, atol=1e-12)
    assert ctl.state.runtime_state == RUNTIME_PLAYING


def test_power_states_gate_programs() -> None:
    """power off stops the program and refuses a new one; power on leaves IDLE (refused);
    brake release allows it again."""
    ctl = _controller()
    ctl.power_off()
    assert ctl.state.robot_mode == ROBOT_MODE_POWER_OFF
    assert ctl.state.runtime_state == RUNTIME_STOPPED
    ctl.start_program("rtde_control", 0, 0)
    assert ctl.state.runtime_state == RUNTIME_STOPPED
    ctl.power_on()
    assert ctl.state.robot_mode == ROBOT_MODE_IDLE
    ctl.start_program("rtde_control", 0, 0)
    assert ctl.state.runtime_state == RUNTIME_STOPPED
    assert ctl.brake_release()
    assert ctl.state.robot_mode == ROBOT_MODE_RUNNING
    ctl.start_program("rtde_control", 0, 0)
    assert ctl.state.runtime_state == RUNTIME_PLAYING
