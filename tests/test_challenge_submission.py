"""The submission format: the template parses (empty and with every part switched on), and
every rule of the strict schema rejects with a message naming the key and the limit."""
import json
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nmsm.challenge import (CHALLENGE_VERSION, LIMITS, PARETIC_MUSCLES, TEMPLATE,
                            SubmissionError, parse_submission, read_submission,
                            read_submissions)

HEAD = f'challenge_version = {CHALLENGE_VERSION}\nteam = "Gait Lab"\ncontact = "a@b.org"\n'


def _full_template():
    """The template with every example part switched on (its '#' removed)."""
    return "\n".join(line[1:] if line.startswith("#") and not line.startswith("# ")
                     and line != "#" else line for line in TEMPLATE.splitlines())


def _rejected(text, *fragments):
    with pytest.raises(SubmissionError) as info:
        parse_submission(text, "sub.toml")
    message = str(info.value)
    assert message.startswith("sub.toml: submission rejected: ")
    for fragment in fragments:
        assert fragment in message, message
    return info.value


def test_the_template_parses_as_the_baseline_and_with_every_part():
    empty = parse_submission(TEMPLATE)
    assert (empty.team, empty.contact, empty.challenge_version) == (
        "my team", "me@example.org", CHALLENGE_VERSION)
    assert empty.exoskeleton is None and empty.fes == () and empty.afo is None
    assert empty.strength_training == {}
    full = parse_submission(_full_template())
    assert full.exoskeleton.torque_per_kg == (0.0, 0.0, 0.0, 0.05, 0.15, 0.25, 0.1, 0.0, 0.0,
                                              0.0)
    assert full.fes[0].muscle == "tibant_r" and full.fes[0].amplitude == 0.2
    assert full.fes[0].windows == ((60.0, 95.0),)
    assert full.strength_training == {"soleus_r": 0.2}
    assert (full.afo.stiffness_per_kg, full.afo.neutral_angle) == (1.0, 0.0)
    assert full.as_dict()["fes"][0]["muscle"] == "tibant_r"


def test_the_template_states_every_limit():
    L = LIMITS
    for number in (L.exo_peak_torque, L.exo_positive_power, L.fes_max_muscles,
                   L.fes_max_amplitude, L.fes_max_windows, L.strength_max_muscles,
                   L.strength_max_increase, L.afo_max_stiffness, L.max_file_bytes):
        assert re.search(rf"(?<![\d.]){re.escape(f'{number:g}')}(?![\d])", TEMPLATE), number
    for key in ("[exoskeleton]", "torque_per_kg", "[[fes]]", "windows", "amplitude",
                "[[strength_training]]", "increase", "[afo]", "stiffness_per_kg",
                "neutral_angle"):
        assert key in TEMPLATE


def test_wrong_challenge_version():
    _rejected(HEAD.replace(f"= {CHALLENGE_VERSION}", "= 99"),
              "key 'challenge_version' = 99 is not this challenge's version",
              f"challenge_version = {CHALLENGE_VERSION}")
    _rejected(HEAD.replace(f"= {CHALLENGE_VERSION}", "= true"), "key 'challenge_version'")


@pytest.mark.parametrize("key", ["challenge_version", "team", "contact"])
def test_missing_required_keys(key):
    text = "\n".join(line for line in HEAD.splitlines() if not line.startswith(key))
    _rejected(text, f"missing key '{key}'")


def test_unknown_keys_at_every_level():
    _rejected(HEAD + "script = 'import os'\n",
              "unknown key 'script' (allowed: challenge_version, team, contact")
    _rejected(HEAD + "[exoskeleton]\ntorque_per_kg = [0,0,0,0]\nside = 'l'\n",
              "unknown key 'exoskeleton.side' in 'exoskeleton' (allowed: torque_per_kg)")
    _rejected(HEAD + "[[fes]]\nmuscle='soleus_r'\namplitude=0.1\nwindows=[[0,10]]\n"
              "frequency=30\n", "unknown key 'fes[0].frequency'")
    _rejected(HEAD + "[[strength_training]]\nmuscle='soleus_r'\nincrease=0.1\nweeks=6\n",
              "unknown key 'strength_training[0].weeks'")
    _rejected(HEAD + "[afo]\nstiffness_per_kg=1\nneutral_angle=0\nmass=0.5\n",
              "unknown key 'afo.mass'")


def test_exoskeleton_limits():
    L = LIMITS
    _rejected(HEAD + "[exoskeleton]\ntorque_per_kg = [0, 0.1, 0.5, 0]\n",
              "key 'exoskeleton.torque_per_kg[2]' = 0.5 is out of range: the limit is "
              f">= -{L.exo_peak_torque:g} and <= {L.exo_peak_torque:g} (peak exoskeleton "
              "torque, N m/kg)")
    _rejected(HEAD + "[exoskeleton]\ntorque_per_kg = [0, 0.1]\n",
              f"has 2 nodes: the limit is {L.exo_min_nodes} to {L.exo_max_nodes} nodes")
    _rejected(HEAD + f"[exoskeleton]\ntorque_per_kg = {[0.0] * (L.exo_max_nodes + 1)}\n",
              f"has {L.exo_max_nodes + 1} nodes")
    _rejected(HEAD + "[exoskeleton]\ntorque_per_kg = [0, 'a', 0, 0]\n",
              "key 'exoskeleton.torque_per_kg[1]' must be a number, got str")
    _rejected(HEAD + "[exoskeleton]\ntorque_per_kg = [0, nan, 0, 0]\n",
              "key 'exoskeleton.torque_per_kg[1]' must be finite")
    _rejected(HEAD + "exoskeleton = 3\n", "key 'exoskeleton' must be a table")


def _fes(muscle="soleus_r", amplitude=0.1, windows="[[10, 40]]"):
    return f"[[fes]]\nmuscle = '{muscle}'\namplitude = {amplitude}\nwindows = {windows}\n"


def test_fes_limits():
    L = LIMITS
    _rejected(HEAD + _fes(amplitude=0.31), "key 'fes[0].amplitude' = 0.31 is out of range: "
              f"the limit is > 0 and <= {L.fes_max_amplitude:g} (FES amplitude cap")
    _rejected(HEAD + _fes(amplitude=0), "key 'fes[0].amplitude' = 0 is out of range")
    _rejected(HEAD + _fes(muscle="soleus_l"),
              "key 'fes[0].muscle' = 'soleus_l' is not a paretic muscle")
    muscles = PARETIC_MUSCLES[:L.fes_max_muscles + 1]
    _rejected(HEAD + "".join(_fes(m) for m in muscles),
              f"key 'fes' has {len(muscles)} entries: the limit is {L.fes_max_muscles} "
              "(FES muscles)")
    _rejected(HEAD + _fes() + _fes(windows="[[50, 70]]"),
              "key 'fes[1].muscle' = 'soleus_r' is stimulated twice")
    _rejected(HEAD + _fes(windows="[[10, 20], [30, 40], [50, 60]]"),
              f"has 3 windows: the limit is {L.fes_max_windows} per muscle")
    _rejected(HEAD + _fes(windows="[[10, 12]]"), "key 'fes[0].windows[0]' = [10, 12] is "
              f"shorter than the limit of {L.fes_min_window:g} % of the cycle")
    _rejected(HEAD + _fes(windows="[[40, 10]]"), "key 'fes[0].windows[0]' = [40, 10]")
    _rejected(HEAD + _fes(windows="[[90, 110]]"), "key 'fes[0].windows[0][1]' = 110 is out "
              "of range: the limit is >= 0 and <= 100 (window end, % of the cycle)")
    _rejected(HEAD + _fes(windows="[[10, 40], [30, 60]]"),
              "windows [10, 40] and [30, 60] overlap")
    _rejected(HEAD + _fes(windows="[]"), "key 'fes[0].windows' must be a non-empty array")
    _rejected(HEAD + "[fes]\nmuscle='soleus_r'\n", "key 'fes' must be an array of tables")
    _rejected(HEAD + "[[fes]]\nmuscle='soleus_r'\n", "missing key 'fes[0].amplitude'",
              "missing key 'fes[0].windows'")


def test_strength_training_limits():
    L = LIMITS
    entry = "[[strength_training]]\nmuscle = '{}'\nincrease = {}\n"
    _rejected(HEAD + entry.format("soleus_r", 0.5), "key 'strength_training[0].increase' = 0.5"
              f" is out of range: the limit is > 0 and <= {L.strength_max_increase:g} "
              "(strength increase, fraction of the maximum isometric force)")
    _rejected(HEAD + entry.format("soleus_r", -0.1), "is out of range")
    muscles = PARETIC_MUSCLES[:L.strength_max_muscles + 1]
    _rejected(HEAD + "".join(entry.format(m, 0.1) for m in muscles),
              f"has {len(muscles)} entries: the limit is {L.strength_max_muscles}")
    _rejected(HEAD + entry.format("soleus_r", 0.1) * 2, "is trained twice")
    _rejected(HEAD + entry.format("heart", 0.1), "'heart' is not a paretic muscle")


def test_afo_limits():
    L = LIMITS
    lo, hi = L.afo_neutral_angle
    afo = "[afo]\nstiffness_per_kg = {}\nneutral_angle = {}\n"
    _rejected(HEAD + afo.format(5, 0), "key 'afo.stiffness_per_kg' = 5 is out of range: the "
              f"limit is > 0 and <= {L.afo_max_stiffness:g} (AFO rotational stiffness")
    _rejected(HEAD + afo.format(1, -30), "key 'afo.neutral_angle' = -30 is out of range: "
              f"the limit is >= {lo:g} and <= {hi:g} (AFO neutral angle, deg")
    _rejected(HEAD + "[afo]\nstiffness_per_kg = 1\n", "missing key 'afo.neutral_angle'")


def test_text_fields():
    _rejected(HEAD.replace('"Gait Lab"', '"../../etc"'), "key 'team' = '../../etc' is not a "
              "team name")
    _rejected(HEAD.replace('"Gait Lab"', '"' + "x" * 65 + '"'),
              "key 'team' is 65 characters long: the limit is 64")
    _rejected(HEAD.replace('"a@b.org"', '"nobody"'), "key 'contact' = 'nobody' is not an "
              "e-mail address")
    _rejected(HEAD + f'description = "{"d" * 201}"\n', "key 'description' is 201 characters "
              "long: the limit is 200")
    _rejected(HEAD.replace('"Gait Lab"', "7"), "key 'team' must be a string, got int")


def test_every_problem_is_listed():
    error = _rejected(HEAD + "[afo]\nstiffness_per_kg = 9\nneutral_angle = 90\n" + "x = 1\n")
    assert len(error.problems) == 3


def test_not_toml_not_utf8_and_oversize_files(tmp_path):
    _rejected(HEAD + "team = 'twice'\n", "not valid TOML")
    _rejected("[[", "not valid TOML")
    path = tmp_path / "big.toml"
    path.write_text(HEAD + "# " + "x" * LIMITS.max_file_bytes + "\n")
    with pytest.raises(SubmissionError, match=rf"big.toml: submission rejected: the file is "
                       rf"\d+ bytes: the limit is {LIMITS.max_file_bytes} bytes"):
        read_submission(path)
    with pytest.raises(SubmissionError, match="the limit is"):
        parse_submission(HEAD + "# " + "x" * LIMITS.max_file_bytes)
    path = tmp_path / "latin1.toml"
    path.write_bytes(HEAD.encode() + b'description = "\xe9"\n')
    with pytest.raises(SubmissionError, match="latin1.toml: submission rejected: is not UTF-8"):
        read_submission(path)
    with pytest.raises(SubmissionError, match="cannot be read"):
        read_submission(tmp_path / "missing.toml")


def test_duplicate_team_names_reject_every_copy(tmp_path):
    (tmp_path / "a.toml").write_text(HEAD)
    (tmp_path / "b.toml").write_text(HEAD.replace('"Gait Lab"', '"gait  LAB"'))
    (tmp_path / "c.toml").write_text(HEAD.replace('"Gait Lab"', '"Other"'))
    (tmp_path / "d.toml").write_text(HEAD + "oops = 1\n")
    (tmp_path / "notes.txt").write_text("not a submission")
    accepted, rejected = read_submissions(tmp_path)
    assert list(accepted) == ["c"]
    assert list(rejected) == ["a", "b", "d"]
    for stem in "ab":
        assert "key 'team' = " in rejected[stem]
        assert "is a duplicate team name: one submission per team, found in a.toml, b.toml" \
            in rejected[stem]
    assert "unknown key 'oops'" in rejected["d"]


def test_nothing_in_a_submission_is_executed(tmp_path):
    marker = tmp_path / "ran"
    code = f"__import__('pathlib').Path({str(marker)!r}).write_text('x')"
    sub = parse_submission(HEAD + f"description = {code!r}\n")
    assert sub.description == code       # kept as text
    assert not marker.exists()


def test_the_template_and_check_commands(tmp_path, capsys):
    from nmsm.challenge.cli import cli_main

    assert cli_main(["template"]) == 0
    template = capsys.readouterr().out
    assert template == TEMPLATE
    path = tmp_path / "sub.toml"
    path.write_text(_full_template())
    assert cli_main(["check", str(path)]) == 0
    parsed = json.loads(capsys.readouterr().out)
    assert parsed["strength_training"] == {"soleus_r": 0.2}
    path.write_text(HEAD + "[afo]\nstiffness_per_kg = 9\nneutral_angle = 0\n")
    assert cli_main(["check", str(path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"nmsm challenge: error: {path}: submission rejected: key "
                          "'afo.stiffness_per_kg' = 9 is out of range")
    assert cli_main([]) == 1 and "usage: nmsm challenge template" in capsys.readouterr().err
    assert cli_main(["score"]) == 1          # no folder (the predictor has a default)
    assert "usage:" in capsys.readouterr().err
    assert cli_main(["score", str(tmp_path / "none"), "--predictor", "a:b"]) == 1
    assert "no such folder of submissions" in capsys.readouterr().err


def test_the_nmsm_command_line_dispatches_to_the_challenge(monkeypatch, capsys):
    from nmsm import cli

    monkeypatch.setitem(cli.COMMANDS, "challenge", "nmsm.challenge.cli:cli_main")
    assert cli.main(["challenge", "template"]) == 0
    assert capsys.readouterr().out == TEMPLATE


@settings(max_examples=60, deadline=None)
@given(amplitude=st.floats(allow_nan=False, allow_infinity=False, width=32),
       increase=st.floats(allow_nan=False, allow_infinity=False, width=32),
       stiffness=st.floats(allow_nan=False, allow_infinity=False, width=32))
def test_a_value_is_accepted_exactly_when_it_is_within_its_limit(amplitude, increase,
                                                                 stiffness):
    L = LIMITS
    text = (HEAD + f"[[fes]]\nmuscle = 'soleus_r'\namplitude = {amplitude!r}\n"
            "windows = [[10, 40]]\n[[strength_training]]\nmuscle = 'soleus_r'\n"
            f"increase = {increase!r}\n[afo]\nstiffness_per_kg = {stiffness!r}\n"
            "neutral_angle = 0\n")
    inside = {"fes[0].amplitude": 0 < amplitude <= L.fes_max_amplitude,
              "strength_training[0].increase": 0 < increase <= L.strength_max_increase,
              "afo.stiffness_per_kg": 0 < stiffness <= L.afo_max_stiffness}
    if all(inside.values()):
        sub = parse_submission(text)
        assert sub.fes[0].amplitude == amplitude and sub.afo.stiffness_per_kg == stiffness
        assert sub.strength_training["soleus_r"] == increase
    else:
        with pytest.raises(SubmissionError) as info:
            parse_submission(text)
        named = {k for k in inside if f"key '{k}'" in str(info.value)}
        assert named == {k for k, ok in inside.items() if not ok}
