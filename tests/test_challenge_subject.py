"""The challenge subject: its version is a hash of its files (any change of a subject file
changes it), its files are complete, and the synergy merge is exact when the merged
synergies were always co-activated (analytical case)."""
import shutil

import numpy as np
import pytest

from nmsm.challenge import subject as S
from nmsm.errors import DataError


def _copy(tmp_path):
    folder = tmp_path / "challenge"
    shutil.copytree(S.subject_folder(), folder)
    return folder


def test_the_version_changes_when_a_subject_file_changes(tmp_path):
    folder = _copy(tmp_path)
    version = S.subject_version(folder)
    assert len(version) == 16 and version == S.subject_version(S.subject_folder())
    settings = S.read_subject_settings(folder)
    for name in ["challenge.toml", *settings["files"].values()]:
        path = folder / name
        original = path.read_bytes()
        path.write_bytes(original + b"\n")
        assert S.subject_version(folder) != version, name
        path.write_bytes(original)
        assert S.subject_version(folder) == version
    extra = folder / "notes.txt"          # a file the subject does not name changes nothing
    extra.write_text("x")
    assert S.subject_version(folder) == version


def test_a_missing_subject_file_is_named(tmp_path):
    folder = _copy(tmp_path)
    name = S.read_subject_settings(folder)["files"]["muscles"]
    (folder / name).unlink()
    with pytest.raises(DataError, match=f"files.muscles: '{name}' is missing"):
        S.subject_version(folder)
    (folder / "challenge.toml").write_text("[subject\n")
    with pytest.raises(DataError, match="not a valid TOML file"):
        S.read_subject_settings(folder)


def test_the_subject_states_its_impairment_with_sources():
    settings = S.read_subject_settings()
    imp = settings["impairment"]
    assert settings["subject"]["paretic_side"] == "r"
    assert imp["synergies"]["paretic"] == 2 < settings["personalization"]["synergies"] == 4
    assert imp["synergies"]["merged_pairs"] == [list(p) for p in S.MERGED_PAIRS]
    assert "J Neurophysiol 103:844-857" in imp["synergies"]["source"]
    assert 0 < imp["strength"]["scale"] < 1 and "Clin Biomech" in imp["strength"]["source"]
    sub = S.load_subject()
    assert sub.muscles.n_synergies == 2 and sub.synergy_activations.shape[1] == 2
    assert sub.weakness == {m: 0.5 for m in ("soleus_r", "gasmed_r", "gaslat_r")}
    assert sub.muscles.strength_vector()[sub.muscles.muscle_names.index("soleus_r")] == 0.5
    np.testing.assert_allclose(sub.muscles.synergy_weights.sum(axis=1), 1.0, atol=1e-9)


def test_merging_co_activated_synergies_is_exact():
    """Pairs (1, 2) and (3, 4) always co-activated (c1 = c2 = a, c3 = c4 = b), weights
    summing to 1: the muscle activations are 2a m12 + 2b m34 with the merged (normalized
    sum) vectors, so the refit is (2a, 2b) and the VAF 1; with independent activations
    the VAF drops below 1."""
    rng = np.random.default_rng(3)
    W = rng.uniform(0.0, 1.0, (4, 6))
    W /= W.sum(axis=1, keepdims=True)
    t = np.linspace(0.0, 1.0, 41)
    a, b = 1 + np.sin(2 * np.pi * t), 1 + np.cos(2 * np.pi * t)
    merged, refit, vaf = S.merge_synergies(W, np.column_stack([a, a, b, b]))
    np.testing.assert_allclose(merged[0], (W[0] + W[1]) / 2, atol=1e-12)
    np.testing.assert_allclose(merged[1], (W[2] + W[3]) / 2, atol=1e-12)
    np.testing.assert_allclose(refit, np.column_stack([2 * a, 2 * b]), atol=1e-9)
    assert vaf == pytest.approx(1.0, abs=1e-12)
    _, _, vaf = S.merge_synergies(W, np.column_stack([a, b, b, a]))
    assert vaf < 0.999


def test_the_challenge_version_names_the_shipped_subject():
    """A change of the subject files changes their hash, which no longer matches the one
    the current challenge version records: the subject cannot change without a new
    version."""
    from nmsm.challenge.rules import CHALLENGE_VERSION, SUBJECT_VERSIONS

    assert S.subject_version() == SUBJECT_VERSIONS[CHALLENGE_VERSION]
    assert S.load_subject().version == SUBJECT_VERSIONS[CHALLENGE_VERSION]


def test_the_shipped_entries_pass_the_schema():
    from nmsm.challenge import read_submissions

    accepted, rejected = read_submissions(S.subject_folder() / "entries")
    assert rejected == {} and sorted(accepted) == ["exoskeleton", "fes", "none"]
    none, exo, fes = accepted["none"], accepted["exoskeleton"], accepted["fes"]
    assert none.exoskeleton is None and not none.fes and none.afo is None
    assert max(exo.exoskeleton.torque_per_kg) == 0.2 and not exo.fes
    assert [ch.muscle for ch in fes.fes] == ["soleus_r", "tibant_r"] and fes.exoskeleton is None
