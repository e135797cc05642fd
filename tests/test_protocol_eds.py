"""The EDS: complete for the issue's object list, read alike by our reader and python-canopen."""

from __future__ import annotations

import canopen
import pytest
from canopen.objectdictionary import ODVariable

from protocol.eds import EDS_PATH, EdsError, load_dictionary, parse_eds

COMMUNICATION = [0x1000, 0x1001, 0x1005, 0x1006, 0x1014, 0x1016, 0x1017, 0x1018, 0x1400, 0x1401,
                 0x1600, 0x1601, 0x1800, 0x1801, 0x1A00, 0x1A01]
CIA402 = [0x603F, 0x6040, 0x6041, 0x605A, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6072,
          0x6076, 0x6077, 0x607A, 0x608F, 0x6090, 0x6091, 0x6502]


def test_every_object_the_issue_lists_is_there() -> None:
    d = load_dictionary(1)
    missing = [hex(i) for i in COMMUNICATION + CIA402 if i not in d.objects]
    assert not missing
    assert any(0x2000 <= i <= 0x2FFF for i in d.objects)  # fault injection, cascade


def test_node_id_resolves_in_cob_ids() -> None:
    for node in (1, 2, 3):
        d = load_dictionary(node)
        assert d.default(0x1014) == 0x80 + node
        assert d.default(0x1400, 1) == 0x200 + node
        assert d.default(0x1401, 1) == 0x80000300 + node  # second set: present, not valid
        assert d.default(0x1800, 1) == 0x180 + node
        assert d.default(0x1801, 1) == 0x280 + node
        assert d.default(0x1018, 4) == node


@pytest.mark.parametrize("node", [1, 3])
def test_python_canopen_reads_the_same_dictionary(node: int) -> None:
    ours = load_dictionary(node)
    theirs = canopen.import_od(str(EDS_PATH), node)
    checked = 0
    for (index, sub), e in ours.items():
        obj = theirs[index]
        var = obj if isinstance(obj, ODVariable) else obj[sub]
        assert var.data_type == e.dtype.code, (index, sub)
        assert var.access_type == e.access, (index, sub)
        assert var.default == e.default, (index, sub)
        assert var.pdo_mappable == e.pdo_mappable, (index, sub)
        if not e.dtype.is_float and e.low is not None:
            assert var.min == e.low and var.max == e.high, (index, sub)
        checked += 1
    assert checked == len(ours) > 100


def test_mappable_objects_are_the_process_data() -> None:
    d = load_dictionary(1)
    rx = {k for k, e in d.items() if e.pdo_mappable and e.writable}
    tx = {k for k, e in d.items() if e.pdo_mappable and e.readable}
    assert {(0x6040, 0), (0x6071, 0), (0x607A, 0), (0x6060, 0)} <= rx
    assert {(0x6041, 0), (0x6064, 0), (0x606C, 0), (0x6077, 0), (0x1001, 0)} <= tx
    assert (0x6041, 0) not in rx  # statusword is read-only


def _minimal(body: str) -> str:
    return ("[MandatoryObjects]\nSupportedObjects=1\n1=0x1000\n[OptionalObjects]\n"
            "SupportedObjects=0\n[ManufacturerObjects]\nSupportedObjects=0\n" + body)


@pytest.mark.parametrize("body, words", [
    ("", "[1000]"),
    ("[1000]\nParameterName=x\nDataType=0x0099\nAccessType=ro\n", "DataType"),
    ("[1000]\nParameterName=x\nDataType=0x0007\nAccessType=rx\n", "AccessType"),
    ("[1000]\nParameterName=x\nDataType=0x0006\nAccessType=rw\nLowLimit=1\nHighLimit=5\n"
     "DefaultValue=9\n", "outside its limits"),
    ("[1000]\nParameterName=x\nDataType=0x0005\nAccessType=rw\nDefaultValue=300\n", "range"),
    ("[1000]\nParameterName=x\nObjectType=0x9\nSubNumber=2\n[1000sub0]\nParameterName=n\n"
     "DataType=0x0005\nAccessType=ro\nDefaultValue=1\n", "SubNumber"),
])
def test_malformed_eds_is_refused_naming_the_place(body: str, words: str) -> None:
    with pytest.raises(EdsError, match=words.replace("[", r"\[").replace("]", r"\]")):
        parse_eds(_minimal(body), 1)


def test_node_id_out_of_range() -> None:
    with pytest.raises(ValueError, match="1..127"):
        load_dictionary(0)
