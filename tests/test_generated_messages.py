"""protocol/messages.py and protocol/enums.py are what tools/gen_messages.py writes.

The generator reads pymavlink's XML definitions; a hand edit of either file, or a
pymavlink whose definitions of the listed messages and enums changed, fails here (rerun
``python tools/gen_messages.py`` and review the diff).
"""

from __future__ import annotations

from dataclasses import fields

import pytest
from pymavlink.dialects.v20 import common as pm

from protocol import enums, messages
from tools import gen_messages as gen


@pytest.fixture(scope="module")
def xml():
    return gen.load_xml()


def test_messages_py_is_the_generators_output_byte_for_byte(xml):
    assert gen.MESSAGES_PY.read_text(encoding="utf-8") == gen.render_messages(xml), (
        "protocol/messages.py differs from tools/gen_messages.py's output: "
        "run `python tools/gen_messages.py` (and do not edit the file by hand)"
    )


def test_enums_py_is_the_generators_output_byte_for_byte(xml):
    assert gen.ENUMS_PY.read_text(encoding="utf-8") == gen.render_enums(xml), (
        "protocol/enums.py differs from tools/gen_messages.py's output: "
        "run `python tools/gen_messages.py` (and do not edit the file by hand)"
    )


def test_check_mode_passes_on_the_checked_in_files(capsys):
    assert gen.main(["--check"]) == 0
    assert capsys.readouterr().out == ""


def test_crc_extra_and_wire_order_computed_from_the_xml_match_pymavlink_for_every_message(xml):
    # Not only the typed ones: the generator's CRC_EXTRA and wire-order code, run over
    # all of common.xml, agrees with pymavlink's generated dialect.
    n = 0
    for x in xml:
        for m in x.message:
            pmcls = pm.mavlink_map[m.id]
            assert gen.compute_crc_extra(m) == pmcls.crc_extra, m.name
            assert [f.name for f in gen.wire_order(m)] == list(pmcls.ordered_fieldnames), m.name
            n += 1
    assert n > 200


def test_every_listed_message_and_enum_is_generated():
    assert sorted(c.msg_name for c in messages.MESSAGE_TYPES.values()) == sorted(gen.MESSAGES)
    for cls in messages.MESSAGE_TYPES.values():
        assert cls.crc_extra == pm.mavlink_map[cls.msg_id].crc_extra
        assert [f.name for f in fields(cls) if not f.kw_only] == pm.mavlink_map[
            cls.msg_id
        ].fieldnames
    assert sorted(enums.__all__) == sorted(gen.camel(s.name) for s in gen.ENUMS)
    for spec in gen.ENUMS:
        assert len(getattr(enums, gen.camel(spec.name))) == len(spec.members), spec.name
