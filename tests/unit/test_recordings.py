"""exotune.core.recordings: mappings, and reading recorded files with every problem named."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from exotune.core.recordings import (
    ColumnMapping,
    MappingError,
    load_mapping,
    load_preset,
    preset_names,
    read_recording,
    scan_folder,
)
from exotune.core.types import Mode
from recordings_synth import exomove_csv, sim_trials, write_exomove_folder

BASE: dict[str, Any] = {
    "name": "test",
    "time": {"column": "t", "unit": "s"},
    "angle": {"right": {"column": "hip_r"}, "left": {"column": "hip_l", "unit": "rad"}},
    "grf": {"right": {"column": "f_r"}, "left": {"column": "f_l"}},
    "labels": {"column": "mode", "kind": "modes", "modes": {"W": "walk", "S": "sit"}},
}


def mapping(**changes: Any) -> ColumnMapping:
    """BASE with top-level keys replaced (tables merged one level)."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in BASE.items()}
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = data[key] | value
        else:
            data[key] = value
    return load_mapping(data)


def csv_text(
    n: int = 101, *, rate_hz: float = 100.0, delimiter: str = ",", modes: list[str] | None = None
) -> str:
    """A small recording: right angle in deg, left in rad (the same motion), GRF, modes.

    The right GRF rises from 0 (a loading), the left falls to 0 (no loaded phase: a warning).
    """
    lines = [delimiter.join(["t", "hip_r", "hip_l", "f_r", "f_l", "mode"])]
    for k in range(n):
        deg = 20.0 + 10.0 * math.sin(k / 5)
        mode = modes[k] if modes is not None else ("W" if k < n // 2 else "S")
        rad = repr(math.radians(-deg))
        values = [f"{k / rate_hz:.4f}", f"{deg:.4f}", rad, str(k), str(n - 1 - k), mode]
        lines.append(delimiter.join(values))
    return "\n".join(lines) + "\n"


def problems(text: str | bytes, m: ColumnMapping | None = None, **kwargs: Any) -> list[str]:
    data = text.encode() if isinstance(text, str) else text
    result = read_recording(data, name="rec.csv", mapping=m or mapping(), **kwargs)
    assert (result.trial is None) == bool(result.problems)
    return [str(p) for p in result.problems]


def replace_cell(text: str, line: int, column: int, value: str) -> str:
    """Text with the field ``column`` (0-based) of 1-based ``line`` replaced."""
    lines = text.split("\n")
    fields = lines[line - 1].split(",")
    fields[column] = value
    lines[line - 1] = ",".join(fields)
    return "\n".join(lines)


# --- mappings ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"tme": {}},
            "mapping key 'tme': unknown key; did you mean 'time'? (allowed here: angle, "
            "checks, description, exo_model, extends, files, format, grf, labels, leg, name, "
            "name_pattern, recursive, time)",
        ),
        (
            {"time": {"column": "t", "unit": "sec"}},
            "mapping key 'time.unit': must be one of s, ms, us, ns, got 'sec'",
        ),
        (
            {"angle": {"right": {"column": "hip_r", "unit": "degree"}}},
            "mapping key 'angle.right.unit': must be 'deg' or 'rad', got 'degree'",
        ),
        (
            {"angle": {"right": {"column": "hip_r", "sign": 2}}},
            "mapping key 'angle.right.sign': must be 1 or -1 (flexion positive), got 2",
        ),
        (
            {"angle": {"right": {"column": "hip_r", "offset_deg": "5"}}},
            "mapping key 'angle.right.offset_deg': must be an integer or a number, got '5'",
        ),
        (
            {"angle": {"middle": {"column": "x"}}},
            "mapping key 'angle.middle': unknown key (allowed here: left, right, unknown)",
        ),
        (
            {"grf": {"right": {"column": "f_r"}}},
            "mapping key 'grf.left': missing; the mapping has angle.left",
        ),
        (
            {"time": {}},
            "mapping key 'time': give time.column, or time.sample_rate_hz when there is none",
        ),
        (
            {"time": {"column": "t", "sample_rate_hz": 100}},
            "mapping key 'time.sample_rate_hz': give it only without time.column "
            "(the rate is then detected)",
        ),
        (
            {"time": {"column": "t", "resample_hz": -5}},
            "mapping key 'time.resample_hz': must be a positive number, got -5",
        ),
        (
            {"format": {"delimiter": "|"}},
            "mapping key 'format.delimiter': must be auto, ',', ';' or tab, got '|'",
        ),
        (
            {"format": {"delimiter": ",", "decimal": ","}},
            "mapping key 'format.decimal': ',' cannot be both the decimal separator and delimiter",
        ),
        ({"recursive": "yes"}, "mapping key 'recursive': must be true or false, got 'yes'"),
        (
            {"labels": {"column": "mode", "kind": "events"}},
            "mapping key 'labels.kind': must be 'modes' or 'markers', got 'events'",
        ),
        (
            {"labels": {"column": "mode", "modes": {"W": "walking"}}},
            "mapping key 'labels.modes.W': must be one of walk, sit, stair_ascent, stair_descent, "
            "got 'walking'",
        ),
        (
            {"labels": {"column": "mode", "markers": {"W>S": "W-X"}}},
            "mapping key 'labels.markers.W>S': must be one of W-S, S-W, W-SA, SA-W, W-SD, SD-W, "
            "got 'W-X'",
        ),
        (
            {"name_pattern": "(?P<subj>x"},
            "mapping key 'name_pattern': is not a valid regular expression "
            "(missing ), unterminated subpattern at position 0)",
        ),
        (
            {"name_pattern": "(?P<code>S\\d+)"},
            "mapping key 'name_pattern': unknown group(s) code; use subject, trial, exo_model",
        ),
        ({"extends": "exomoove"}, "mapping key 'extends': no preset 'exomoove'; presets: exomove"),
        (
            {"time": {"column": "t", "tolerance": 10**400}},
            "mapping key 'time.tolerance': must be a finite number, got 1000000",
        ),
        (
            {"time": {"column": "t", "offset": 1}},
            "mapping key 'time.offset': unknown key (allowed here: column, max_gap_s, "
            "origin, resample_hz, sample_rate_hz, tolerance, unit)",
        ),
        (
            {"leg": "both"},
            "mapping key 'leg': must be a leg the mapping has (right, left), got 'both'",
        ),
    ],
)
def test_every_mapping_mistake_names_its_key(change: dict[str, Any], message: str) -> None:
    data = BASE | change
    with pytest.raises(MappingError) as caught:
        load_mapping(data)
    assert str(caught.value)[: len(message)] == message  # a huge number is cut


def test_mapping_text_is_toml_or_json_and_bad_text_is_named() -> None:
    toml = 'time = {column = "t"}\n[angle.right]\ncolumn = "a"\n[grf.right]\ncolumn = "g"\n'
    json = (
        '{"time": {"column": "t"}, "angle": {"right": {"column": "a"}}, '
        '"grf": {"right": {"column": "g"}}}'
    )
    assert load_mapping(toml).angle == load_mapping(json).angle
    with pytest.raises(MappingError, match="^the mapping is not valid TOML: "):
        load_mapping("time = [")
    with pytest.raises(MappingError, match="^the mapping is not valid JSON: "):
        load_mapping('{"time": ')
    with pytest.raises(MappingError) as caught:
        load_mapping('{"time": {"column": "t"}, "grf": {"right": {"column": "g"}}}')
    assert str(caught.value) == "mapping key 'angle': missing; give angle.left and/or angle.right"


def test_a_mapping_extending_the_preset_corrects_it_key_by_key() -> None:
    assert "exomove" in preset_names()
    preset = load_preset("exomove")
    fixed = load_mapping(
        'extends = "exomove"\nname = "exomove-lab"\n[angle.right]\nunit = "rad"\n'
        '[labels]\ncolumn = "Event"\n'
    )
    assert fixed.name == "exomove-lab"
    assert fixed.angle["right"].unit == "rad"
    assert fixed.angle["right"].column == preset.angle["right"].column  # kept
    assert fixed.labels is not None
    assert preset.labels is not None
    assert fixed.labels.column == "Event"
    assert fixed.labels.kind == preset.labels.kind == "markers"
    assert fixed.time_column == preset.time_column


def test_the_leg_must_be_one_the_mapping_has() -> None:
    only_right = load_mapping(
        {
            "time": {"column": "t"},
            "angle": {"right": {"column": "hip_r"}},
            "grf": {"right": {"column": "f_r"}},
        }
    )
    assert only_right.pick_leg(None) == "right"
    with pytest.raises(MappingError) as caught:
        only_right.pick_leg("left")
    assert str(caught.value) == "mapping key 'angle.left': the mapping has no angle of the left leg"
    with pytest.raises(MappingError) as caught:
        mapping().pick_leg(None)
    assert str(caught.value) == (
        "mapping key 'leg': the mapping has angles of both legs; choose one of left, right"
    )


# --- reading -------------------------------------------------------------------------------


def test_rad_and_deg_and_left_and_right_pick_the_right_column() -> None:
    text = csv_text().encode()
    right = read_recording(text, name="r.csv", mapping=mapping(), leg="right").trial
    left = read_recording(
        text,
        name="r.csv",
        mapping=mapping(angle={"left": {"column": "hip_l", "unit": "rad", "sign": -1}}),
        leg="left",
    ).trial
    assert right is not None
    assert left is not None
    assert np.allclose(right.thigh_angle_deg, left.thigh_angle_deg, atol=1e-9)
    assert right.grf[3] == 3.0
    assert left.grf[3] == 97.0
    assert right.metadata["leg"] == "right"
    assert left.metadata["leg"] == "left"
    assert right.metadata["source"] == "imported with mapping test"
    assert right.mode is not None
    assert list(right.mode[:2]) == [Mode.WALK.code] * 2
    assert right.mode[-1] == Mode.SIT.code


def test_out_of_range_angle_after_rad_to_deg_is_named_on_every_line() -> None:
    m = mapping(angle={"left": {"column": "hip_l", "unit": "rad", "sign": 1}})
    text = replace_cell(replace_cell(csv_text(), 4, 2, "3.5"), 9, 2, "-2")
    assert problems(text, m, leg="left") == [
        "rec.csv, line 4, column hip_l: thigh angle 200.535 deg (from 3.5 rad) is outside the "
        "plausible range [-90, 180] deg; check the unit, sign and offset_deg of the mapping",
        "rec.csv, line 9, column hip_l: thigh angle -114.592 deg (from -2 rad) is outside the "
        "plausible range [-90, 180] deg; check the unit, sign and offset_deg of the mapping",
    ]
    # The same file read as degrees would be in range: the plausibility check finds the unit.
    assert problems(
        csv_text(), mapping(angle={"left": {"column": "hip_l", "unit": "deg"}}), leg="left"
    ) == [
        "rec.csv, column hip_l: the thigh angle read in degrees never goes beyond ±3.2 (largest "
        '|value| 0.524): it looks like radians; set angle.left.unit = "rad"'
    ]


def test_every_bad_value_of_the_file_is_reported_not_only_the_first() -> None:
    text = csv_text()
    text = replace_cell(text, 3, 1, "nan")
    text = replace_cell(text, 5, 3, "")
    text = replace_cell(text, 6, 3, "heavy")
    text = replace_cell(text, 7, 0, "inf")
    text = replace_cell(text, 8, 5, "run")
    assert problems(text, leg="right") == [
        "rec.csv, line 3, column hip_r: value 'nan' is not a finite number",
        "rec.csv, line 5, column f_r: empty value; expected a number",
        "rec.csv, line 6, column f_r: value 'heavy' is not a number",
        "rec.csv, line 7, column t: value 'inf' is not a finite number",
        "rec.csv, line 8, column mode: unknown mode label 'run'; known: walk, sit, "
        "stair_ascent, stair_descent, W, S (add it to labels.modes, or to labels.blank)",
    ]  # by line, whichever check found them


def test_missing_columns_are_named_with_their_mapping_key() -> None:
    text = csv_text().replace("hip_r", "hipR", 1).replace("mode", "label", 1)
    assert problems(text, leg="right") == [
        "rec.csv, line 1, column hip_r: column 'hip_r' (mapping key angle.right.column) is not "
        "in the header; the header has 't', 'hipR', 'hip_l', 'f_r', 'f_l', 'label'",
        "rec.csv, line 1, column mode: column 'mode' (mapping key labels.column) is not in the "
        "header; the header has 't', 'hipR', 'hip_l', 'f_r', 'f_l', 'label'",
    ]


def test_a_wrong_delimiter_says_which_one_the_file_uses() -> None:
    text = csv_text(delimiter=";")
    assert problems(text, mapping(format={"delimiter": ";"}), leg="right") == []
    assert problems(text, mapping(format={"delimiter": "auto"}), leg="right") == []
    assert problems(text, mapping(format={"delimiter": ","}), leg="right")[0] == (
        "rec.csv, line 1, column t: column 't' (mapping key time.column) is not in the header; "
        "the header has 't;hip_r;hip_l;f_r;f_l;mode'; is the delimiter ';'? "
        "(mapping key format.delimiter)"
    )


def test_decimal_commas_with_semicolons() -> None:
    text = csv_text(delimiter=";")
    lines = text.split("\n")
    converted = "\n".join([lines[0], *(line.replace(".", ",") for line in lines[1:])])
    result = read_recording(
        converted.encode(),
        name="x.csv",
        mapping=mapping(format={"decimal": ","}),
        leg="right",
    )
    expected = read_recording(text.encode(), name="x.csv", mapping=mapping(), leg="right")
    assert result.trial is not None
    assert expected.trial is not None
    assert np.array_equal(result.trial.thigh_angle_deg, expected.trial.thigh_angle_deg)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "rec.csv: the file is empty"),
        (b"\n# only a comment\n\n", "rec.csv: the file has no data"),
        (
            b"t,hip_r,f_r\n0,\xe9,1\n",
            "rec.csv, line 2: the file is not UTF-8 text (byte 0xe9); save it as UTF-8",
        ),
        ("t,hip_r".encode("utf-16"), "rec.csv: the file is UTF-16 text; save it as UTF-8"),
        (b"t,hip_r\x00,f_r\n", "rec.csv, line 1: the file contains NUL characters; is it text?"),
    ],
)
def test_unreadable_files(data: bytes, message: str) -> None:
    assert problems(data, leg="right") == [message]


def test_header_without_samples_and_short_rows() -> None:
    header = csv_text().split("\n")[0]
    assert problems(header + "\n", leg="right") == [
        "rec.csv, line 1: the file has a header but no samples"
    ]
    text = csv_text().split("\n")
    text[2] = "0.01,20"
    assert problems("\n".join(text), leg="right") == [
        "rec.csv, line 3, column f_r: the row has 2 fields but column f_r is field 4"
    ]


def test_time_going_backwards_or_repeating_and_gaps_too_long() -> None:
    text = replace_cell(csv_text(), 5, 0, "0.0100")
    assert problems(text, leg="right") == [
        "rec.csv, line 5, column t: time 0.01 s goes backwards from 0.02 s (line 4); "
        "times must increase strictly",
    ]
    lines = csv_text(n=140).split("\n")
    gap = "\n".join(lines[:11] + lines[26:])  # 15 samples (0.15 s) dropped
    assert problems(gap, leg="right") == [
        "rec.csv, line 12, column t: gap of 0.16 s after line 11 (about 15 missing samples), "
        "longer than time.max_gap_s = 0.1 s",
    ]
    short_gap = "\n".join(lines[:11] + lines[14:])  # 3 samples dropped: resampled
    result = read_recording(short_gap.encode(), name="g.csv", mapping=mapping(), leg="right")
    assert result.ok
    assert result.resampled
    assert result.trial is not None
    assert len(result.trial) == 140
    repeat = replace_cell(csv_text(), 5, 0, "0.0200")
    assert problems(repeat, leg="right") == [
        "rec.csv, line 5, column t: time 0.02 s repeats the time of the previous sample "
        "(line 4); times must increase strictly",
    ]


def test_time_units_and_a_given_sample_rate() -> None:
    text = csv_text()
    lines = text.split("\n")
    in_ms = "\n".join(
        [
            lines[0],
            *(
                replace_cell(line, 1, 0, f"{float(line.split(',')[0]) * 1000:g}")
                for line in lines[1:]
                if line
            ),
        ]
    )
    ms = read_recording(
        in_ms.encode(),
        name="m.csv",
        mapping=mapping(time={"column": "t", "unit": "ms"}),
        leg="right",
    )
    assert ms.ok
    assert ms.sample_rate_hz == pytest.approx(100.0)
    no_time = load_mapping(BASE | {"time": {"sample_rate_hz": 50}})
    fixed = read_recording(text.encode(), name="n.csv", mapping=no_time, leg="right")
    assert fixed.trial is not None
    assert fixed.trial.time_s[1] == pytest.approx(0.02)
    assert fixed.trial.metadata["sample_rate_hz"] == "50"


def test_markers_and_per_sample_modes_give_the_same_labels() -> None:
    modes = ["W"] * 6 + ["S"] * 8 + ["W"] * 87
    by_mode = read_recording(
        csv_text(modes=modes).encode(), name="m.csv", mapping=mapping(), leg="right"
    )
    marker_column = [
        "" if k == 0 or modes[k] == modes[k - 1] else ("W-S" if modes[k] == "S" else "S-W")
        for k in range(len(modes))
    ]
    marker_mapping = mapping(labels={"column": "mode", "kind": "markers", "initial_mode": "walk"})
    by_marker = read_recording(
        csv_text(modes=marker_column).encode(), name="m.csv", mapping=marker_mapping, leg="right"
    )
    assert by_mode.trial is not None
    assert by_marker.trial is not None
    assert by_mode.trial.mode is not None
    assert by_marker.trial.mode is not None
    assert np.array_equal(by_mode.trial.mode, by_marker.trial.mode)
    assert by_mode.labels == by_marker.labels == 3


def test_unknown_and_impossible_markers() -> None:
    marker_mapping = mapping(labels={"column": "mode", "kind": "markers", "initial_mode": "walk"})
    column = [""] * 101
    column[3], column[8], column[12] = "W-X", "S-W", "W-SA"
    assert problems(csv_text(modes=column), marker_mapping, leg="right") == [
        "rec.csv, line 5, column mode: unknown transition marker 'W-X'; known: W-S, S-W, W-SA, "
        "SA-W, W-SD, SD-W (add it to labels.markers, or to labels.blank)",
        "rec.csv, line 10, column mode: marker 'S-W' (S-W) starts from sit but the mode is walk "
        "since line 2",
    ]


def test_loaded_flag_becomes_grf_zero_or_one() -> None:
    text = csv_text()
    lines = text.split("\n")
    flagged = "\n".join(
        [
            lines[0],
            *(
                replace_cell(line, 1, 3, "on" if k % 2 else "off")
                for k, line in enumerate(lines[1:])
                if line
            ),
        ]
    )
    m = mapping(grf={"right": {"column": "f_r", "loaded_values": ["on"]}})
    result = read_recording(flagged.encode(), name="f.csv", mapping=m, leg="right")
    assert result.trial is not None
    assert list(result.trial.grf[:4]) == [0.0, 1.0, 0.0, 1.0]
    blank = replace_cell(flagged, 4, 3, "")
    assert problems(blank, m, leg="right") == [
        "rec.csv, line 4, column f_r: empty value; expected a loaded flag (on = loaded)"
    ]


def test_a_file_of_another_subject_by_its_name() -> None:
    m = mapping(name_pattern=r"(?P<subject>S\d+)_(?P<trial>\w+)\.csv$")
    data = csv_text().encode()
    own = read_recording(data, name="S01_walk.csv", mapping=m, leg="right", subject="S01")
    assert own.trial is not None
    assert own.trial.metadata["subject"] == "S01"
    assert "trial" not in own.trial.metadata  # a part of the file name: not kept
    other = read_recording(data, name="S02_walk.csv", mapping=m, leg="right", subject="S01")
    assert [str(p) for p in other.problems] == [
        "S02_walk.csv: the file is of subject 'S02' (from its name) but the import is for "
        "subject 'S01'"
    ]
    odd = read_recording(data, name="walk.csv", mapping=m, leg="right", subject="S01")
    assert [str(p) for p in odd.problems] == [
        "walk.csv: the file name does not match name_pattern "
        "'(?P<subject>S\\\\d+)_(?P<trial>\\\\w+)\\\\.csv$'"
    ]


def test_problems_per_file_are_capped_with_a_count() -> None:
    lines = csv_text(n=1200).split("\n")
    bad = "\n".join([lines[0], *(replace_cell(line, 1, 3, "x") for line in lines[1:] if line)])
    found = read_recording(bad.encode(), name="b.csv", mapping=mapping(), leg="right").problems
    assert len(found) == 1001
    assert str(found[-1]) == "b.csv: … and 200 more problems not listed"


# --- the ExoMove preset, on SYNTHETIC files in its assumed layout --------------------------


def test_a_synthetic_exomove_folder_is_read_with_the_preset(tmp_path: Path) -> None:
    write_exomove_folder(tmp_path, subject="S01", n_files=2)
    (tmp_path / "notes.md").write_text("not a trial")
    report = scan_folder(tmp_path, load_preset("exomove"), subject="S01")
    assert [f.name for f in report.files] == ["eWalk/S01/trial_1.csv", "eWalk/S01/trial_2.csv"]
    assert report.ok
    simulated = sim_trials(2)[0]
    first = report.files[0].trial
    assert first is not None
    assert simulated.mode is not None
    assert np.array_equal(first.mode, simulated.mode[:1500])
    assert np.array_equal(first.thigh_angle_deg, simulated.thigh_angle_deg[:1500])
    assert first.metadata["exo_model"] == "ewalk"
    assert first.metadata["source"] == "imported with mapping exomove"
    left = scan_folder(tmp_path, load_preset("exomove"), subject="S01", leg="left")
    assert left.files[0].trial is not None
    assert np.array_equal(
        left.files[0].trial.thigh_angle_deg, sim_trials(2)[1].thigh_angle_deg[:1500]
    )
    other = scan_folder(tmp_path, load_preset("exomove"), subject="S07")
    assert not other.ok
    assert len(other.problems) == 2


def test_exomove_files_with_tabs_are_detected() -> None:
    right, left = sim_trials(2)
    text = exomove_csv(right, left, n=300, delimiter="\t")
    result = read_recording(text.encode(), name="S01_t.csv", mapping=load_preset("exomove"))
    assert result.ok, result.problems


def test_resampling_to_an_absurd_rate_is_a_problem_not_a_huge_trial() -> None:
    m = mapping(time={"column": "t", "resample_hz": 5000})
    assert problems(csv_text(), m, leg="right") == [
        "rec.csv: resampling 101 samples over 1 s at 5000 Hz would give 5e+03 samples, "
        "more than 20 times as many; check time.unit and time.resample_hz"
    ]
    with pytest.raises(MappingError, match=r"'time.resample_hz': must be a rate gait is recorded"):
        mapping(time={"column": "t", "resample_hz": 1e6})


# --- review findings (issue 9): names, long fields, the exoskeleton model ------------------


@pytest.mark.parametrize(
    ("path", "groups"),
    [
        ("eWalk/S03/trial_2.csv", {"exo_model": "eWalk", "subject": "S03", "trial": "trial_2"}),
        ("S03_trial_2.csv", {"subject": "S03", "trial": "trial_2"}),
        ("data/S03/walk.csv", {"subject": "S03", "trial": "walk"}),
        (
            "exomove/autonomyo/S03/t1.csv",
            {"exo_model": "autonomyo", "subject": "S03", "trial": "t1"},
        ),
        ("autonomyo-2/x/S03-t1.csv", {"exo_model": "autonomyo", "subject": "S03", "trial": "t1"}),
        ("trial.csv", {"trial": "trial"}),
        ("ewalk.csv", {"trial": "ewalk"}),
    ],
)
def test_the_exomove_name_pattern_finds_exoskeleton_subject_and_trial(
    path: str, groups: dict[str, str]
) -> None:
    pattern = load_preset("exomove").name_pattern
    assert pattern is not None
    found = pattern.search(path)
    assert found is not None
    assert {k: v for k, v in found.groupdict().items() if v} == groups


def test_the_exomove_name_pattern_is_not_catastrophic_on_long_paths() -> None:
    # The old pattern took ~70 s on this path (cubic backtracking); the new one is linear.
    pattern = load_preset("exomove").name_pattern
    assert pattern is not None
    assert pattern.search("ewalk/" * 32_000 + "x") is None
    found = pattern.search("ewalk/" * 32_000 + "S01_x.csv")
    assert found is not None
    assert found["subject"] == "S01"


def test_a_quoted_field_beyond_the_csv_field_limit_is_a_problem_of_its_line() -> None:
    lines = csv_text().split("\n")
    lines[3] = lines[3] + ',"' + "x" * 200_000 + '"'
    assert problems("\n".join(lines), leg="right") == [
        'rec.csv, line 4: a field is longer than 131072 characters; is a quote (") left open?'
    ]
    lines = csv_text().split("\n")
    lines[0] = '"' + "x" * 200_000 + '",' + lines[0]
    assert problems("\n".join(lines), leg="right") == [
        'rec.csv, line 1: a field is longer than 131072 characters; is a quote (") left open?'
    ]


def test_the_exoskeleton_comes_from_the_path_or_mapping_and_must_be_the_subjects() -> None:
    preset = load_preset("exomove")
    assert preset.exo_model == ""
    right, left = sim_trials(2)
    data = exomove_csv(right, left, n=300).encode()
    plain = read_recording(data, name="S01/t.csv", mapping=preset, exo_model="autonomyo")
    assert plain.trial is not None
    assert plain.trial.metadata["exo_model"] == "autonomyo"  # the subject's model applies
    own = read_recording(data, name="autonomyo/S01/t.csv", mapping=preset, exo_model="autonomyo")
    assert own.trial is not None
    assert own.trial.metadata["exo_model"] == "autonomyo"
    other = read_recording(data, name="autonomyo/S01/t.csv", mapping=preset, exo_model="ewalk")
    assert [str(p) for p in other.problems] == [
        "autonomyo/S01/t.csv: the file is of exoskeleton 'autonomyo' (from its path) but the "
        "subject's exoskeleton is 'ewalk'"
    ]
    named = load_mapping({"extends": "exomove", "exo_model": "autonomyo"})
    wrong = read_recording(data, name="S01/t.csv", mapping=named, exo_model="ewalk")
    assert [str(p) for p in wrong.problems] == [
        "S01/t.csv: the file is of exoskeleton 'autonomyo' (from the mapping's exo_model) but "
        "the subject's exoskeleton is 'ewalk'"
    ]
    # The pattern may see more of the path than the name shown in problems and metadata.
    seen = read_recording(
        data, name="t.csv", mapping=preset, exo_model="ewalk", path="x/autonomyo/S01/t.csv"
    )
    assert [str(p) for p in seen.problems] == [
        "t.csv: the file is of exoskeleton 'autonomyo' (from its path) but the subject's "
        "exoskeleton is 'ewalk'"
    ]


def test_the_source_names_the_mapping_not_the_file() -> None:
    result = read_recording(
        csv_text().encode(), name="Jane Doe.csv", mapping=mapping(), leg="right"
    )
    assert result.trial is not None
    assert result.trial.metadata["source"] == "imported with mapping test"
