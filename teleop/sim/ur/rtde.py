"""RTDE wire protocol (version 2) as the controller speaks it: message types, field types.

Every message is ``>H size`` (including the 3-byte header), ``>B type``, payload, big-endian.
Field names and types follow Universal Robots' RTDE guide; ur_rtde decodes outputs with its
own name -> type table, so the types here must be UR's official ones.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

# Message types.
RTDE_REQUEST_PROTOCOL_VERSION = ord("V")  # 86
RTDE_GET_URCONTROL_VERSION = ord("v")  # 118
RTDE_TEXT_MESSAGE = ord("M")  # 77
RTDE_DATA_PACKAGE = ord("U")  # 85
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")  # 79
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")  # 73
RTDE_CONTROL_PACKAGE_START = ord("S")  # 83
RTDE_CONTROL_PACKAGE_PAUSE = ord("P")  # 80

HEADER = struct.Struct(">HB")
MAX_MESSAGE = 65535

# Type name -> struct format (without byte order).
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
VECTOR_LENGTHS: dict[str, int] = {
    "VECTOR3D": 3,
    "VECTOR6D": 6,
    "VECTOR6INT32": 6,
    "VECTOR6UINT32": 6,
}


def _output_types() -> dict[str, str]:
    types: dict[str, str] = {}
    for name in (
        "target_q target_qd target_qdd target_current target_moment actual_q actual_qd "
        "actual_current joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force "
        "target_TCP_pose target_TCP_speed joint_temperatures actual_joint_voltage ft_raw_wrench "
        "payload_inertia actual_current_as_torque tcp_offset actual_current_window "
        "tcp_force_scalar_window"
    ).split():
        types[name] = "VECTOR6D"
    for name in (
        "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum "
        "actual_main_voltage actual_robot_voltage actual_robot_current "
        "standard_analog_input0 standard_analog_input1 standard_analog_output0 "
        "standard_analog_output1 io_current tool_analog_input0 tool_analog_input1 "
        "tool_output_current tool_temperature payload tcp_force_scalar "
        "speed_scaling_combined"
    ).split():
        types[name] = "DOUBLE"
    for name in (
        "runtime_state robot_status_bits safety_status_bits analog_io_types tool_mode "
        "tool_analog_input_types output_bit_registers0_to_31 output_bit_registers32_to_63 "
        "input_bit_registers0_to_31 input_bit_registers32_to_63 script_control_line "
        "euromap67_input_bits euromap67_output_bits"
    ).split():
        types[name] = "UINT32"
    for name in "actual_digital_input_bits actual_digital_output_bits".split():
        types[name] = "UINT64"
    for name in "robot_mode safety_mode safety_status tool_output_voltage".split():
        types[name] = "INT32"
    for name in "tool_output_mode tool_digital_output0_mode tool_digital_output1_mode".split():
        types[name] = "UINT8"
    types["joint_mode"] = "VECTOR6INT32"
    for name in "actual_tool_accelerometer payload_cog elbow_position elbow_velocity".split():
        types[name] = "VECTOR3D"
    for i in range(48):
        types[f"output_int_register_{i}"] = "INT32"
        types[f"output_double_register_{i}"] = "DOUBLE"
        types[f"input_int_register_{i}"] = "INT32"
        types[f"input_double_register_{i}"] = "DOUBLE"
    for i in range(64, 128):
        types[f"output_bit_register_{i}"] = "BOOL"
        types[f"input_bit_register_{i}"] = "BOOL"
    return types


def _input_types() -> dict[str, str]:
    types: dict[str, str] = {
        "speed_slider_mask": "UINT32",
        "speed_slider_fraction": "DOUBLE",
        "standard_digital_output_mask": "UINT8",
        "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8",
        "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8",
        "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8",
        "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE",
        "standard_analog_output_1": "DOUBLE",
        "input_bit_registers0_to_31": "UINT32",
        "input_bit_registers32_to_63": "UINT32",
        "external_force_torque": "VECTOR6D",
    }
    for i in range(48):
        types[f"input_int_register_{i}"] = "INT32"
        types[f"input_double_register_{i}"] = "DOUBLE"
    for i in range(64, 128):
        types[f"input_bit_register_{i}"] = "BOOL"
    return types


OUTPUT_TYPES: dict[str, str] = _output_types()
INPUT_TYPES: dict[str, str] = _input_types()

Value = float | int | bool | tuple[float, ...] | tuple[int, ...]


def split_names(payload: bytes) -> list[str]:
    """Comma-separated variable names; empty names (the trailing comma) are dropped."""
    text = payload.decode("ascii", errors="replace")
    return [name.strip() for name in text.split(",") if name.strip()]


@dataclass(frozen=True, slots=True)
class Recipe:
    """A set-up output or input recipe: its id, names, types and packer."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]
    packer: struct.Struct  # the values only, big-endian, without the recipe id

    @classmethod
    def build(cls, recipe_id: int, names: Sequence[str], types: Sequence[str]) -> Recipe:
        """A recipe over ``names`` whose types are all known."""
        fmt = ">" + "".join(TYPE_FORMATS[t] for t in types)
        return cls(recipe_id, tuple(names), tuple(types), struct.Struct(fmt))

    def unpack(self, data: bytes) -> dict[str, Value]:
        """Decode a data package body (after the recipe id) into name -> value."""
        flat = self.packer.unpack(data)
        values: dict[str, Value] = {}
        index = 0
        for name, type_name in zip(self.names, self.types, strict=True):
            length = VECTOR_LENGTHS.get(type_name, 0)
            if length:
                values[name] = tuple(flat[index : index + length])
                index += length
            else:
                values[name] = flat[index]
                index += 1
        return values

    def pack(self, values: dict[str, Value]) -> bytes:
        """Encode name -> value (every recipe name present) as a data package body."""
        flat: list[float | int | bool] = []
        for name, type_name in zip(self.names, self.types, strict=True):
            value = values[name]
            if VECTOR_LENGTHS.get(type_name, 0):
                assert isinstance(value, tuple)
                flat.extend(value)
            else:
                assert not isinstance(value, tuple)
                flat.append(value)
        return self.packer.pack(*flat)


def message(msg_type: int, payload: bytes = b"") -> bytes:
    """One framed RTDE message."""
    return HEADER.pack(len(payload) + HEADER.size, msg_type) + payload
