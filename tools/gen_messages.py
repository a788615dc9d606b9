"""Write protocol/messages.py and protocol/enums.py from pymavlink's MAVLink definitions.

The typed messages and enums the project handles are listed below (:data:`MESSAGES`,
:data:`ENUMS`); everything about them (field names, definition order, C types, array
lengths, units, enum links, descriptions, enum values, bitmask or not) is read from the
XML that pymavlink ships (``pymavlink/dialects/v20/common.xml`` and the files it
includes), parsed with pymavlink's own ``mavparse``. CRC_EXTRA is computed here from the
XML and checked against pymavlink's generated dialect, as is the wire order.

    python tools/gen_messages.py          # rewrite both files
    python tools/gen_messages.py --check  # exit 1 if either differs from what it would write

``tests/test_generated_messages.py`` fails when the checked-in files are not byte for
byte what this script writes (a hand edit, or a pymavlink whose definitions changed).
To handle a new message or enum member, add its name below and rerun.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pymavlink
from pymavlink.dialects.v20 import common as dialect
from pymavlink.generator import mavparse

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script: import this checkout's protocol.crc
    sys.path.insert(0, str(ROOT))

from protocol.crc import mcrf4xx  # noqa: E402

XML_DIR = Path(pymavlink.__file__).parent / "dialects" / "v20"
XML_ROOT = "common.xml"
MESSAGES_PY = ROOT / "protocol" / "messages.py"
ENUMS_PY = ROOT / "protocol" / "enums.py"

MESSAGES: tuple[str, ...] = (
    "HEARTBEAT",
    "SYS_STATUS",
    "SYSTEM_TIME",
    "PING",
    "SET_MODE",
    "PARAM_REQUEST_READ",
    "PARAM_REQUEST_LIST",
    "PARAM_VALUE",
    "PARAM_SET",
    "GPS_RAW_INT",
    "ATTITUDE",
    "ATTITUDE_QUATERNION",
    "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT",
    "MISSION_ITEM",
    "MISSION_REQUEST",
    "MISSION_SET_CURRENT",
    "MISSION_CURRENT",
    "MISSION_REQUEST_LIST",
    "MISSION_COUNT",
    "MISSION_CLEAR_ALL",
    "MISSION_ITEM_REACHED",
    "MISSION_ACK",
    "MISSION_REQUEST_INT",
    "MISSION_ITEM_INT",
    "VFR_HUD",
    "COMMAND_INT",
    "COMMAND_LONG",
    "COMMAND_ACK",
    "SET_POSITION_TARGET_LOCAL_NED",
    "POSITION_TARGET_LOCAL_NED",
    "SET_POSITION_TARGET_GLOBAL_INT",
    "POSITION_TARGET_GLOBAL_INT",
    "TIMESYNC",
    "BATTERY_STATUS",
    "AUTOPILOT_VERSION",
    "HOME_POSITION",
    "MESSAGE_INTERVAL",
    "EXTENDED_SYS_STATE",
    "STATUSTEXT",
)
"""The messages that get a typed class (named by CamelCase: ``GPS_RAW_INT`` → ``GpsRawInt``)."""


@dataclass(frozen=True)
class EnumSpec:
    """One enum: its MAVLink name, the members the project uses, how they are named.

    A member is ``"NAME"`` for the entry ``prefix + NAME`` (``prefix`` defaults to the enum's
    name and ``_``), or ``"NAME=ENTRY"`` when the Python name is not the entry's tail.
    """

    name: str
    members: tuple[str, ...]
    prefix: str | None = None


ENUMS: tuple[EnumSpec, ...] = (
    EnumSpec("MAV_TYPE", ("GENERIC", "FIXED_WING", "QUADROTOR", "GCS")),
    EnumSpec("MAV_AUTOPILOT", ("GENERIC", "ARDUPILOTMEGA", "INVALID", "PX4")),
    EnumSpec(
        "MAV_MODE_FLAG",
        (
            "CUSTOM_MODE_ENABLED",
            "TEST_ENABLED",
            "AUTO_ENABLED",
            "GUIDED_ENABLED",
            "STABILIZE_ENABLED",
            "HIL_ENABLED",
            "MANUAL_INPUT_ENABLED",
            "SAFETY_ARMED",
        ),
    ),
    EnumSpec(
        "MAV_STATE",
        ("UNINIT", "BOOT", "CALIBRATING", "STANDBY", "ACTIVE", "CRITICAL", "EMERGENCY"),
    ),
    EnumSpec("MAV_LANDED_STATE", ("UNDEFINED", "ON_GROUND", "IN_AIR", "TAKEOFF", "LANDING")),
    EnumSpec("MAV_VTOL_STATE", ("UNDEFINED",)),
    EnumSpec(
        "MAV_RESULT",
        ("ACCEPTED", "TEMPORARILY_REJECTED", "DENIED", "UNSUPPORTED", "FAILED", "IN_PROGRESS"),
    ),
    EnumSpec(
        "MAV_CMD",
        (
            "NAV_WAYPOINT",
            "NAV_LOITER_UNLIM",
            "NAV_LOITER_TIME",
            "NAV_RETURN_TO_LAUNCH",
            "NAV_LAND",
            "NAV_TAKEOFF",
            "DO_SET_MODE",
            "DO_JUMP",
            "DO_CHANGE_SPEED",
            "DO_SET_MISSION_CURRENT",
            "COMPONENT_ARM_DISARM",
            "MISSION_START",
            "GET_MESSAGE_INTERVAL",
            "SET_MESSAGE_INTERVAL",
            "REQUEST_MESSAGE",
            "REQUEST_AUTOPILOT_CAPABILITIES",
            "GUIDED_CHANGE_SPEED",
            "GUIDED_CHANGE_ALTITUDE",
            "GUIDED_CHANGE_HEADING",
        ),
    ),
    EnumSpec(
        "MAV_FRAME",
        (
            "GLOBAL",
            "LOCAL_NED",
            "MISSION",
            "GLOBAL_RELATIVE_ALT",
            "LOCAL_ENU",
            "GLOBAL_INT",
            "GLOBAL_RELATIVE_ALT_INT",
            "LOCAL_OFFSET_NED",
            "BODY_NED",
            "BODY_OFFSET_NED",
            "GLOBAL_TERRAIN_ALT",
            "GLOBAL_TERRAIN_ALT_INT",
        ),
    ),
    EnumSpec(
        "MAV_SEVERITY",
        ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG"),
    ),
    EnumSpec(
        "MAV_PARAM_TYPE",
        (
            "UINT8",
            "INT8",
            "UINT16",
            "INT16",
            "UINT32",
            "INT32",
            "UINT64",
            "INT64",
            "REAL32",
            "REAL64",
        ),
    ),
    EnumSpec("MAV_MISSION_TYPE", ("MISSION", "FENCE", "RALLY", "ALL")),
    EnumSpec(
        "MAV_MISSION_RESULT",
        (
            "ACCEPTED",
            "ERROR",
            "UNSUPPORTED_FRAME",
            "UNSUPPORTED",
            "NO_SPACE",
            "INVALID",
            "INVALID_PARAM1",
            "INVALID_PARAM2",
            "INVALID_PARAM3",
            "INVALID_PARAM4",
            "INVALID_PARAM5_X",
            "INVALID_PARAM6_Y",
            "INVALID_PARAM7",
            "INVALID_SEQUENCE",
            "DENIED",
            "OPERATION_CANCELLED",
        ),
        prefix="MAV_MISSION_",
    ),
    EnumSpec(
        "MISSION_STATE",
        ("UNKNOWN", "NO_MISSION", "NOT_STARTED", "ACTIVE", "PAUSED", "COMPLETE"),
    ),
    EnumSpec(
        "MAV_PROTOCOL_CAPABILITY",
        (
            "MISSION_FLOAT",
            "PARAM_FLOAT",
            "MISSION_INT",
            "COMMAND_INT",
            "PARAM_ENCODE_BYTEWISE",
            "SET_POSITION_TARGET_LOCAL_NED",
            "SET_POSITION_TARGET_GLOBAL_INT",
            "MAVLINK2",
        ),
    ),
    EnumSpec(
        "MAV_SYS_STATUS_SENSOR",
        (
            "GYRO_3D=MAV_SYS_STATUS_SENSOR_3D_GYRO",
            "ACCEL_3D=MAV_SYS_STATUS_SENSOR_3D_ACCEL",
            "MAG_3D=MAV_SYS_STATUS_SENSOR_3D_MAG",
            "ABSOLUTE_PRESSURE=MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE",
            "GPS=MAV_SYS_STATUS_SENSOR_GPS",
            "AHRS=MAV_SYS_STATUS_AHRS",
            "PREARM_CHECK=MAV_SYS_STATUS_PREARM_CHECK",
        ),
    ),
    EnumSpec(
        "POSITION_TARGET_TYPEMASK",
        (
            "X_IGNORE",
            "Y_IGNORE",
            "Z_IGNORE",
            "VX_IGNORE",
            "VY_IGNORE",
            "VZ_IGNORE",
            "AX_IGNORE",
            "AY_IGNORE",
            "AZ_IGNORE",
            "FORCE_SET",
            "YAW_IGNORE",
            "YAW_RATE_IGNORE",
        ),
    ),
)
"""The enums (named by CamelCase: ``MAV_CMD`` → ``MavCmd``) and their members the project uses."""

_HEADER = """\
# Generated by tools/gen_messages.py from pymavlink's MAVLink definitions
# (pymavlink/dialects/v20/{root} and the files it includes). Do not edit: change the
# generator's lists and run `python tools/gen_messages.py`. tests/test_generated_messages.py
# fails when this file is not what the generator writes.
"""

_MESSAGES_PROLOGUE = '''\
"""Typed, frozen MAVLink messages: what the project sees past the codec.

One frozen dataclass per message the project handles, with MAVLink's field names in
MAVLink's definition order (extensions last), so a message reads like its XML
definition; :class:`GenericMessage` for every other message. Integers are ints, floats
floats, ``char[]`` fields ``str``, arrays tuples. Units are MAVLink's (in the comments);
conversions to SI and to the ENU frame happen in the code that uses them.

Every message carries the header of the frame it came in (``src_system``,
``src_component``, ``packet_seq``, ``signed``: :class:`Message`, in
:mod:`protocol.message_base`) as keyword-only fields; when sending, these are ignored
(the encoder stamps its own). ``msg_id``, ``msg_name`` and ``crc_extra`` are class
attributes of the typed messages; the codec checks them and the fields against
pymavlink's dialect. This module has no pymavlink import: it is pure data.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

from protocol.message_base import GenericMessage, Message

__all__ = [
{all}]
'''

_ENUMS_PROLOGUE = '''\
"""The MAVLink enum values this project uses, as Python enums.

Generated from pymavlink's XML definitions (``common.xml`` and the files it includes):
bitmask enums are :class:`enum.IntFlag`, the others :class:`enum.IntEnum`. Only the
members the project handles are listed; add them to the generator's list as needed.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

__all__ = [
{all}]
'''

_INT_TYPES = {"int8_t", "uint8_t", "int16_t", "uint16_t", "int32_t", "uint32_t"}
_INT_TYPES |= {"int64_t", "uint64_t"}
_FLOAT_TYPES = {"float", "double"}
_WIDTH = 88  # docstrings wrap here (code lines may reach ruff's 100)


def camel(name: str) -> str:
    """``GPS_RAW_INT`` → ``GpsRawInt``."""
    return "".join(w.capitalize() for w in name.lower().split("_"))


def load_xml(root: str = XML_ROOT) -> list[mavparse.MAVXML]:
    """``root`` and every file it includes, parsed by pymavlink's ``mavparse``."""
    out: list[mavparse.MAVXML] = []
    todo, seen = [root], set()
    while todo:
        name = todo.pop(0)
        if name in seen:
            continue
        seen.add(name)
        with contextlib.redirect_stdout(io.StringIO()):  # mavparse prints its warnings
            x = mavparse.MAVXML(str(XML_DIR / name), wire_protocol_version="2.0")
        out.append(x)
        todo += x.include
    return out


def _first_sentence(text: str) -> str:
    text = " ".join(text.split())
    for m in re.finditer(r"\.(\s|$)", text):
        before = text[: m.start()]
        if re.search(r"(\be\.g|\bi\.e|\betc|\bvs)$", before):
            continue
        return before + "."
    return text.rstrip(".") + "." if text else ""


def _docstring(title: str, description: str) -> list[str]:
    """A class docstring: ``title: first sentence.`` on one line if it fits, else wrapped."""
    sentence = _first_sentence(description).replace("\\", "\\\\").replace('"""', "'''")
    one = f'    """{title}: {sentence}"""' if sentence else f'    """{title}."""'
    if len(one) <= 100:
        return [one]
    body = textwrap.wrap(sentence, _WIDTH - 4)
    return [f'    """{title}.', "", *(f"    {line}" for line in body), '    """']


def _n_base(msg: mavparse.MAVType) -> int:
    """How many fields precede the extensions."""
    return msg.extensions_start if msg.extensions_start else len(msg.fields)


def wire_order(msg: mavparse.MAVType) -> list[mavparse.MAVField]:
    """MAVLink's wire order: base fields by type size, largest first (stable), then extensions."""
    n = _n_base(msg)
    return sorted(msg.fields[:n], key=lambda f: -f.type_length) + list(msg.fields[n:])


def compute_crc_extra(msg: mavparse.MAVType) -> int:
    """CRC_EXTRA: the CRC of the name and the base fields' types, names and array lengths."""
    base = wire_order(msg)[: _n_base(msg)]
    data = (msg.name + " ").encode()
    for f in base:
        data += f"{f.type} {f.name} ".encode()
        if f.array_length:
            data += bytes((f.array_length,))
    crc = mcrf4xx(data)
    return (crc & 0xFF) ^ (crc >> 8)


def _field_line(f: mavparse.MAVField) -> str:
    n = f.array_length
    if f.type == "char":
        annot, default = "str", '""'
    elif f.type in _INT_TYPES:
        annot, default = ("tuple[int, ...]", f"(0,) * {n}") if n else ("int", "0")
    elif f.type in _FLOAT_TYPES:
        annot, default = ("tuple[float, ...]", f"(0.0,) * {n}") if n else ("float", "0.0")
    else:
        raise SystemExit(f"gen_messages: no Python type for MAVLink type {f.type!r}")
    notes = [f.enum] if f.enum else []
    if f.units:
        notes.append(f.units.strip("[]"))
    notes.append(f"{f.type}[{n}]" if n else f.type)
    return f"    {f.name}: {annot} = {default}  # {', '.join(notes)}"


def _message_class(msg: mavparse.MAVType) -> list[str]:
    pm = dialect.mavlink_map.get(msg.id)
    if pm is None or pm.msgname != msg.name:
        raise SystemExit(f"gen_messages: {msg.name} (#{msg.id}) is not in pymavlink's dialect")
    names = [f.name for f in msg.fields]
    if names != list(pm.fieldnames):
        raise SystemExit(f"gen_messages: {msg.name} fields {names} != pymavlink {pm.fieldnames}")
    if [f.name for f in wire_order(msg)] != list(pm.ordered_fieldnames):
        raise SystemExit(f"gen_messages: {msg.name}: wire order differs from pymavlink's")
    extra = compute_crc_extra(msg)
    if extra != pm.crc_extra or extra != msg.crc_extra:
        raise SystemExit(f"gen_messages: {msg.name}: CRC_EXTRA {extra} != pymavlink's")
    lines = [
        "",
        "",
        "@dataclass(frozen=True, slots=True)",
        f"class {camel(msg.name)}(Message):",
        *_docstring(f"{msg.name} (#{msg.id})", msg.description),
        "",
        f"    msg_id: ClassVar[int] = {msg.id}",
        f'    msg_name: ClassVar[str] = "{msg.name}"',
        f"    crc_extra: ClassVar[int] = {extra}",
    ]
    n_base = _n_base(msg)
    for i, f in enumerate(msg.fields):
        if i == n_base:
            lines.append("    # extensions: zero when the sender's frame does not carry them")
        lines.append(_field_line(f))
    return lines


def _all_block(names: list[str]) -> str:
    return "".join(f'    "{n}",\n' for n in names)


def render_messages(xml: list[mavparse.MAVXML] | None = None) -> str:
    """The text of protocol/messages.py."""
    xml = load_xml() if xml is None else xml
    by_name = {m.name: m for x in xml for m in x.message}
    missing = [n for n in MESSAGES if n not in by_name]
    if missing:
        raise SystemExit(f"gen_messages: not in the XML: {missing}")
    msgs = sorted((by_name[n] for n in MESSAGES), key=lambda m: m.id)
    classes = [camel(m.name) for m in msgs]
    exported = ["MESSAGE_TYPES", *sorted([*classes, "GenericMessage", "Message"])]
    out = [_HEADER.format(root=XML_ROOT) + _MESSAGES_PROLOGUE.format(all=_all_block(exported))]
    for m in msgs:
        out.append("\n".join(_message_class(m)) + "\n")
    out.append(
        "\n\nMESSAGE_TYPES: Mapping[int, type[Message]] = MappingProxyType(\n"
        "    {\n        c.msg_id: c\n        for c in (\n"
        + "".join(f"            {c},\n" for c in classes)
        + '        )\n    }\n)\n"""Typed message class by MAVLink message id."""\n'
    )
    return "".join(out)


def _enum_members(spec: EnumSpec, entries: dict[str, int]) -> list[tuple[str, int]]:
    """(Python name, value) of each listed member, checked against pymavlink's dialect."""
    prefix = spec.prefix if spec.prefix is not None else spec.name + "_"
    out = []
    for m in spec.members:
        py, _, entry = m.partition("=")
        entry = entry or prefix + py
        if entry not in entries:
            raise SystemExit(f"gen_messages: {spec.name} has no entry {entry}")
        if not py.isidentifier():
            raise SystemExit(f"gen_messages: {spec.name}: {py!r} is not a Python name")
        if getattr(dialect, entry, None) != entries[entry]:
            raise SystemExit(f"gen_messages: {entry} differs from pymavlink's dialect")
        out.append((py, entries[entry]))
    return out


def render_enums(xml: list[mavparse.MAVXML] | None = None) -> str:
    """The text of protocol/enums.py."""
    xml = load_xml() if xml is None else xml
    by_name: dict[str, mavparse.MAVEnum] = {}
    entries: dict[str, dict[str, int]] = {}
    for x in xml:
        for e in x.enum:  # an enum may be continued in another file: merge its entries
            by_name.setdefault(e.name, e)
            entries.setdefault(e.name, {}).update({en.name: int(en.value) for en in e.entry})
    missing = [s.name for s in ENUMS if s.name not in by_name]
    if missing:
        raise SystemExit(f"gen_messages: enums not in the XML: {missing}")
    exported = sorted(camel(s.name) for s in ENUMS)
    out = [_HEADER.format(root=XML_ROOT) + _ENUMS_PROLOGUE.format(all=_all_block(exported))]
    for spec in ENUMS:
        e = by_name[spec.name]
        flag = bool(e.bitmask)
        lines = ["", "", f"class {camel(spec.name)}({'IntFlag' if flag else 'IntEnum'}):"]
        lines += _docstring(spec.name, e.description)
        lines.append("")
        for py, value in _enum_members(spec, entries[spec.name]):
            lines.append(f"    {py} = {hex(value) if flag and value >= 0x10000 else value}")
        out.append("\n".join(lines) + "\n")
    return "".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 on a difference")
    args = ap.parse_args(argv)
    xml = load_xml()
    stale = []
    for path, text in ((MESSAGES_PY, render_messages(xml)), (ENUMS_PY, render_enums(xml))):
        if path.exists() and path.read_text(encoding="utf-8") == text:
            continue
        stale.append(path)
        if not args.check:
            path.write_text(text, encoding="utf-8")
    for path in stale:
        verb = "differs from the generator's output" if args.check else "written"
        print(f"{path.relative_to(ROOT)}: {verb}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
