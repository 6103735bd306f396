"""Property-based tests of the XML readers: the NMSM Pipeline's .osimx (MTP, NCP, GCP
files), its MTP and JMP settings, OpenSim's IK setup and ExternalLoads files, and
``nmsm convert``'s reader of the four tools' settings. Mutations of the shipped files
(truncation, a deleted or duplicated element, a leaf's text replaced by junk, NaN, inf or
huge numbers, a UTF-8 BOM, CRLF line ends, another root element) either read back the
original's data (BOM, CRLF) or some data, or raise DataError / SettingsError naming the
file (with the parser's line and column for malformed XML); never another exception.

Bounded: MAX_EXAMPLES per property and reader (no deadline on a loaded machine). The
bugs they found are pinned by the plain tests at the end.
"""
from __future__ import annotations

import re
import shutil

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

from nmsm import convert, dynamics, jmp, reference_files
from nmsm.datasets import uf_subject_3
from nmsm.errors import DataError, SettingsError

MAX_EXAMPLES = 40
FUZZ = hsettings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.function_scoped_fixture,
                                        HealthCheck.too_slow])
ROOT = uf_subject_3()
REF = ROOT / "reference_results"
LOADS_TABLE = pd.DataFrame({f"{p}{s}{a}": np.zeros(3) for p in ("ground_force_", "1_ground_force_")
                            for s in ("v", "p", "") for a in "xyz"})


def _external_loads(path):
    return dynamics.external_loads_from_xml(path, _LoadsTable())


class _LoadsTable(dict):
    """Every column an ExternalForce may name (zeros)."""

    def __contains__(self, key):
        return True

    def __getitem__(self, key):
        return np.zeros(3)


READERS = {
    "osimx mtp": (REF / "mtp" / "MTPResultsV3" / "UF_Subject_3_reduced_muscles_mtp.osimx",
                  reference_files.read_osimx),
    "osimx ncp": (REF / "ncp" / "NCPResultsV1" / "UF_Subject_3_reduced_muscles_mtp_ncp.osimx",
                  reference_files.read_osimx),
    "osimx gcp": (REF / "gcp" / "GCPResultsV4" / "bodyModel_gcp.osimx",
                  reference_files.read_osimx),
    "mtp settings": (REF / "mtp" / "MTPSettingsV3.xml", reference_files.read_reference_settings),
    "jmp settings": (REF / "jmp" / "JMPSettingsSimultaneous.xml",
                     lambda p: jmp.tasks_from_reference_settings(p, ROOT / "markers")),
    "ik setup": (ROOT / "settings" / "IKSettings.xml", jmp.read_ik_marker_weights),
    "external loads": (ROOT / "settings" / "ExternalForces.xml", _external_loads),
    "convert mtp": (REF / "mtp" / "MTPSettingsV3.xml", convert.convert_settings),
    "convert ncp": (REF / "ncp" / "NCPSettingsV1.xml", convert.convert_settings),
    "convert gcp": (REF / "gcp" / "GCPSettingsV4.xml", convert.convert_settings),
    "convert jmp": (REF / "jmp" / "JMPSettingsSimultaneous.xml", convert.convert_settings),
}
KINDS = sorted(READERS)
JUNK = ["abc", "nan", "NaN", "inf", "-inf", "1e400", "-1e999", "1e-400", "", "   ", "1,5",
        "0x10", "1 2 3 4", "true", "&amp;", "\u00e9\u4e2d", "9" * 400, "-0", "1e308"]
LEAF = re.compile(r"<([A-Za-z_][\w.-]*)(\s[^<>]*)?>([^<>]*)</\1>")
ELEMENT = re.compile(r"<([A-Za-z_][\w.-]*)(\s[^<>]*)?(/>|>[^<>]*</\1>)")


class _Originals(dict):
    def __repr__(self):          # hypothesis prints the arguments of a failing example
        return "originals"


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """kind -> (file text, path of the copy the readers read, the original's data)."""
    folder = tmp_path_factory.mktemp("xml")
    out = _Originals()
    for kind, (src, read) in READERS.items():
        path = folder / kind.replace(" ", "_") / src.name
        path.parent.mkdir()
        shutil.copy(src, path)
        out[kind] = (src.read_text(), path, repr(read(path)))
    return out


def _outcome(kind, path, data: bytes):
    """The reader's result (repr) on ``data`` written to ``path``, or None after a
    DataError / SettingsError that names the file."""
    path.write_bytes(data)
    try:
        return repr(READERS[kind][1](path))
    except (DataError, SettingsError) as exc:
        assert str(path) in str(exc), f"{kind}: the error does not name the file: {exc}"
        if isinstance(exc, DataError) and exc.path is not None:
            assert exc.path == str(path), (exc.path, path)
        return None


def _mutate(tmp_path, originals, kind, text):
    folder = tmp_path / kind.replace(" ", "_")
    folder.mkdir(exist_ok=True)
    return _outcome(kind, folder / originals[kind][1].name, text.encode("utf-8"))


@FUZZ
@given(kind=st.sampled_from(KINDS), where=st.floats(0.0, 1.0))
def test_truncation(originals, tmp_path, kind, where):
    text = originals[kind][0]
    cut = int(where * (len(text) - 1))
    _mutate(tmp_path, originals, kind, text[:cut])


@FUZZ
@given(kind=st.sampled_from(KINDS), bom=st.booleans(), crlf=st.booleans())
def test_bom_and_crlf_read_the_same_data(originals, tmp_path, kind, bom, crlf):
    text = originals[kind][0]
    if crlf:
        text = text.replace("\r\n", "\n").replace("\n", "\r\n")
    want = _mutate(tmp_path, originals, kind, text)   # at the same path (convert names it)
    got = _mutate(tmp_path, originals, kind, ("\ufeff" if bom else "") + text)
    assert got is not None and got == want


@FUZZ
@given(kind=st.sampled_from(KINDS), which=st.integers(0, 10 ** 6), duplicate=st.booleans())
def test_a_deleted_or_duplicated_element(originals, tmp_path, kind, which, duplicate):
    text = originals[kind][0]
    found = list(ELEMENT.finditer(text))
    m = found[which % len(found)]
    new = m.group(0) * 2 if duplicate else ""
    _mutate(tmp_path, originals, kind, text[:m.start()] + new + text[m.end():])


@FUZZ
@given(kind=st.sampled_from(KINDS), which=st.integers(0, 10 ** 6),
       junk=st.sampled_from(JUNK) | st.text(max_size=8))
def test_a_leaf_value_replaced_by_junk(originals, tmp_path, kind, which, junk):
    text = originals[kind][0]
    found = list(LEAF.finditer(text))
    m = found[which % len(found)]
    junk = junk.replace("<", "").replace("&", "&amp;") if junk != "&amp;" else junk
    new = f"<{m.group(1)}{m.group(2) or ''}>{junk}</{m.group(1)}>"
    _mutate(tmp_path, originals, kind, text[:m.start()] + new + text[m.end():])


@FUZZ
@given(kind=st.sampled_from(KINDS), where=st.floats(0.0, 1.0),
       junk=st.sampled_from(["<", ">", "&", "</x>", "<a>", "\x00", "]]>", "<!--", "\ufffe",
                             '"', "<!DOCTYPE x [<!ENTITY a 'b'>]>", "&undefined;"]))
def test_random_insertions(originals, tmp_path, kind, where, junk):
    text = originals[kind][0]
    cut = int(where * len(text))
    _mutate(tmp_path, originals, kind, text[:cut] + junk + text[cut:])


@pytest.mark.parametrize("kind", KINDS)
def test_another_root_element_or_not_xml(originals, tmp_path, kind):
    text = originals[kind][0]
    root = re.search(r"<([A-Za-z_][\w.-]*)[\s>]", text[text.index("?>") + 2:] if "?>" in text
                     else text).group(1)
    renamed = re.sub(rf"(</?){root}([\s>])", r"\1SomethingElse\2", text)
    assert renamed != text
    _mutate(tmp_path, originals, kind, renamed)
    folder = tmp_path / kind.replace(" ", "_")
    for raw in (b"", b"\x00\x01\x02binary", b"\xff\xfe<\x00a\x00>\x00", b"{\"json\": 1}"):
        assert _outcome(kind, folder / originals[kind][1].name, raw) is None


def test_a_parse_error_names_file_line_and_column(tmp_path):
    path = tmp_path / "model.osimx"
    path.write_text("<NMSMPipelineDocument>\n  <OsimxModel>\n  </Osimx>\n")
    with pytest.raises(DataError, match=r"model\.osimx: not a readable \.osimx "
                       r"file: mismatched tag: line 3, column 4") as err:
        reference_files.read_osimx(path)
    assert err.value.path == str(path) and err.value.line == 3


# ---- regressions of the bugs found ------------------------------------------------------
def _osimx(tmp_path, body):
    path = tmp_path / "x.osimx"
    path.write_text(f"<NMSMPipelineDocument><OsimxModel name='m'>{body}</OsimxModel>"
                    "</NMSMPipelineDocument>")
    return path


@pytest.mark.parametrize("count", ["nan", "inf", "2.5", "-1"])
def test_osimx_synergy_count_must_be_a_whole_positive_number(tmp_path, count):
    path = _osimx(tmp_path, "<RCNLSynergySet><RCNLSynergy><muscle_group_name>g"
                  f"</muscle_group_name><num_synergies>{count}</num_synergies></RCNLSynergy>"
                  "</RCNLSynergySet>")
    with pytest.raises(DataError, match=rf"x\.osimx: synergy group 'g': '{count}' is not a "
                       "whole number"):
        reference_files.read_osimx(path)


@pytest.mark.parametrize("value", ["nan", "inf", "-1e999"])
def test_osimx_values_must_be_finite(tmp_path, value):
    path = _osimx(tmp_path, "<RCNLMuscleSet><RCNLMuscle name='soleus_r'>"
                  f"<optimal_fiber_length>{value}</optimal_fiber_length></RCNLMuscle>"
                  "</RCNLMuscleSet>")
    with pytest.raises(DataError, match=rf"x\.osimx: muscle 'soleus_r': optimal_fiber_length: "
                       f"'{value}' is not a finite number"):
        reference_files.read_osimx(path)


def test_mtp_settings_synergy_count_is_checked(tmp_path, originals):
    text = originals["mtp settings"][0]
    bad = re.sub(r"<number_of_synergies>[^<]*<", "<number_of_synergies>three<", text)
    assert bad != text
    path = tmp_path / "MTPSettings.xml"
    path.write_text(bad)
    with pytest.raises(SettingsError, match=r"MTPSettings\.xml: .*number_of_synergies: "
                       "'three' is not a whole number"):
        reference_files.read_reference_settings(path)


@pytest.mark.parametrize("tag, value", [("time_range", "0.5 x"), ("index", "first"),
                                        ("translation_bounds", "wide")])
def test_jmp_settings_numbers_are_checked(tmp_path, originals, tag, value):
    text = originals["jmp settings"][0]
    bad = re.sub(rf"<{tag}>[^<]*<", f"<{tag}>{value}<", text, count=1)
    assert bad != text
    path = tmp_path / "JMPSettings.xml"
    path.write_text(bad)
    with pytest.raises(SettingsError, match=rf"JMPSettings\.xml: task '.*'.*{tag}: "
                       f"'{value}' is not a number"):
        jmp.tasks_from_reference_settings(path, ROOT / "markers")


def test_jmp_joint_without_its_frame_transformation_is_named(tmp_path, originals):
    text = originals["jmp settings"][0]
    bad = re.sub(r"<parent_frame_transformation>.*?</parent_frame_transformation>", "", text,
                 count=1, flags=re.S)
    assert bad != text
    path = tmp_path / "JMPSettings.xml"
    path.write_text(bad)
    with pytest.raises(SettingsError, match=r"JMPSettings\.xml: task '.*', joint '.*': no "
                       "parent_frame_transformation"):
        jmp.tasks_from_reference_settings(path, ROOT / "markers")


EVERY_LEAF_JUNK = ["abc", "nan", "inf", "1e400", "2.5", "", "-1"]
LEAVES = 80


@pytest.mark.parametrize("kind", KINDS)
def test_every_leaf_with_each_bad_value(originals, tmp_path, kind):
    """Not sampled: every leaf element of the file (every k-th of a long file, at most
    LEAVES) with each of EVERY_LEAF_JUNK (the sampled properties above missed the convert
    reader's integers)."""
    text = originals[kind][0]
    found = list(LEAF.finditer(text))
    cases = 0
    for m in found[::-(-len(found) // LEAVES)]:
        for junk in EVERY_LEAF_JUNK:
            new = f"<{m.group(1)}{m.group(2) or ''}>{junk}</{m.group(1)}>"
            _mutate(tmp_path, originals, kind, text[:m.start()] + new + text[m.end():])
            cases += 1
    assert cases >= 7 * 10, cases
