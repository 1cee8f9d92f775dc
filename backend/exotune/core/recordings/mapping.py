"""The column mapping: how a recorded CSV/TSV file's columns become an exotune trial.

A mapping is written as TOML (or sent as the same structure in JSON); every key is
documented in ``docs/import.md``. :func:`load_mapping` validates it completely and
raises :class:`MappingError` naming the key of the first mistake.
"""

from __future__ import annotations

import difflib
import json
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from ..types import MODES, TRANSITIONS, Mode, Transition
from .channel_keys import (
    DEFAULT_MAX_GAP_S,
    DEFAULT_TOLERANCE,
    angle_tables,
    default_leg,
    ignored_checks,
    load_tables,
    time_table,
)
from .mapping_values import MappingError, column_value, mode_name, texts
from .transforms import (
    ANGLE_UNITS,
    GRF_UNITS,
    MAPPING_LEGS,
    TIME_ORIGINS,
    TIME_UNITS,
    UNKNOWN_LEG,
    AngleColumn,
    Column,
    LoadColumn,
)

DELIMITERS: dict[str, str | None] = {"auto": None, ",": ",", ";": ";", "\t": "\t", "tab": "\t"}
DEFAULT_FILES: tuple[str, ...] = ("*.csv", "*.tsv", "*.txt")
#: A mapping may extend a preset that extends another; deeper chains are a mistake.
MAX_EXTENDS_DEPTH = 4

__all__ = [
    "ANGLE_UNITS",
    "DEFAULT_MAX_GAP_S",
    "DEFAULT_TOLERANCE",
    "GRF_UNITS",
    "TIME_ORIGINS",
    "TIME_UNITS",
    "AngleColumn",
    "Column",
    "ColumnMapping",
    "LabelSpec",
    "LoadColumn",
    "MappingError",
    "load_mapping",
    "load_preset",
    "parse_mapping_text",
    "preset_names",
]


@dataclass(frozen=True, slots=True)
class LabelSpec:
    """Ground truth: a column of mode names, or of transition markers."""

    column: Column
    kind: str  # "modes" or "markers"
    modes: Mapping[str, Mode]
    markers: Mapping[str, Transition]
    initial_mode: Mode
    blank: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class ColumnMapping:
    """A validated column mapping (see ``docs/import.md`` for every key)."""

    name: str
    angle: Mapping[str, AngleColumn]
    grf: Mapping[str, LoadColumn]
    time_column: Column | None = None
    time_unit: str = "s"
    time_origin: str = "first"
    sample_rate_hz: float | None = None
    tolerance: float = DEFAULT_TOLERANCE
    max_gap_s: float = DEFAULT_MAX_GAP_S
    resample_hz: float | None = None
    labels: LabelSpec | None = None
    files: tuple[str, ...] = DEFAULT_FILES
    recursive: bool = False
    delimiter: str | None = None
    comment: str | None = "#"
    header: bool = True
    skip_lines: int = 0
    decimal: str = "."
    exo_model: str = ""
    leg: str | None = None
    name_pattern: re.Pattern[str] | None = None
    ignore_checks: frozenset[str] = frozenset()
    source: Mapping[str, Any] = field(default_factory=dict)

    def pick_leg(self, leg: str | None) -> str:
        """Return the leg to import: ``leg``, else the mapping's ``leg``, else its only leg."""
        chosen = leg or self.leg or (next(iter(self.angle)) if len(self.angle) == 1 else None)
        if chosen is None:
            legs = ", ".join(sorted(self.angle))
            raise MappingError("leg", f"the mapping has angles of both legs; choose one of {legs}")
        if chosen not in MAPPING_LEGS:
            raise MappingError("leg", f"must be 'left', 'right' or 'unknown', got {chosen!r}")
        if chosen not in self.angle:
            what = "a leg of unknown side" if chosen == UNKNOWN_LEG else f"the {chosen} leg"
            raise MappingError(f"angle.{chosen}", f"the mapping has no angle of {what}")
        return chosen


_SCHEMA: dict[str, Any] = {
    "name": str,
    "extends": str,
    "description": str,
    "exo_model": str,
    "leg": str,
    "files": list,
    "recursive": bool,
    "name_pattern": str,
    "format": {"delimiter": str, "comment": str, "header": bool, "skip_lines": int, "decimal": str},
    "time": {
        "column": (str, int),
        "unit": str,
        "origin": str,
        "sample_rate_hz": (int, float),
        "tolerance": (int, float),
        "max_gap_s": (int, float),
        "resample_hz": (int, float),
    },
    "angle": {
        leg: {"column": (str, int), "unit": str, "sign": int, "offset_deg": (int, float)}
        for leg in MAPPING_LEGS
    },
    "grf": {
        leg: {
            "column": (str, int),
            "loaded_values": list,
            "sign": int,
            "scale": (int, float),
            "offset": (int, float),
            "unit": str,
        }
        for leg in MAPPING_LEGS
    },
    "checks": {"ignore": list},
    "labels": {
        "column": (str, int),
        "kind": str,
        "initial_mode": str,
        "blank": list,
        "modes": dict,
        "markers": dict,
    },
}


def preset_names() -> list[str]:
    """Names of the presets shipped with exotune."""
    folder = resources.files(__package__).joinpath("presets")
    return sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )


def _preset_text(name: str) -> str:
    if name not in preset_names():
        raise MappingError("extends", f"no preset {name!r}; presets: {', '.join(preset_names())}")
    return resources.files(__package__).joinpath("presets", f"{name}.toml").read_text("utf-8")


def load_preset(name: str) -> ColumnMapping:
    """Load a preset shipped with exotune (``exomove``, …) by name."""
    return load_mapping(_preset_text(name), default_name=name)


def parse_mapping_text(text: str) -> dict[str, Any]:
    """Parse mapping text: a JSON object when it starts with '{', TOML otherwise."""
    if text.lstrip().startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MappingError("", f"the mapping is not valid JSON: {exc}") from None
        if not isinstance(data, dict):
            raise MappingError("", "the mapping must be a JSON object")
        return data
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MappingError("", f"the mapping is not valid TOML: {exc}") from None


def load_mapping(source: str | Mapping[str, Any], *, default_name: str = "custom") -> ColumnMapping:
    """Validate a mapping given as TOML/JSON text or as a parsed object.

    ``extends = "<preset>"`` starts from that preset and replaces its keys one by one
    (tables are merged, every other value replaced).
    """
    data = parse_mapping_text(source) if isinstance(source, str) else dict(source)
    merged = _resolve(data, depth=0)
    return _build(merged, default_name=str(data.get("name", default_name)))


def _resolve(data: Mapping[str, Any], *, depth: int) -> dict[str, Any]:
    _check_keys(data, _SCHEMA, "")
    base_name = data.get("extends")
    if base_name is None:
        return dict(data)
    if depth >= MAX_EXTENDS_DEPTH:
        raise MappingError("extends", f"presets extend each other more than {depth} deep")
    base = _resolve(tomllib.loads(_preset_text(base_name)), depth=depth + 1)
    return _merge(base, {k: v for k, v in data.items() if k != "extends"})


def _merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _type_name(expected: Any) -> str:
    names = {str: "text", int: "an integer", float: "a number", bool: "true or false"}
    names |= {list: "a list", dict: "a table"}
    kinds = expected if isinstance(expected, tuple) else (expected,)
    return " or ".join(names[k] for k in kinds)


def _check_keys(data: Mapping[str, Any], schema: Mapping[str, Any], prefix: str) -> None:
    """Refuse unknown keys and values of the wrong type, naming the key."""
    for key, value in data.items():
        path = f"{prefix}{key}"
        if key not in schema:
            close = difflib.get_close_matches(str(key), list(schema), n=1)
            hint = f"; did you mean {prefix + close[0]!r}?" if close else ""
            raise MappingError(
                path, f"unknown key{hint} (allowed here: {', '.join(sorted(schema))})"
            )
        expected = schema[key]
        if isinstance(expected, dict):
            if not isinstance(value, Mapping):
                raise MappingError(path, f"must be a table, got {value!r}")
            _check_keys(value, expected, f"{path}.")
            continue
        kinds = expected if isinstance(expected, tuple) else (expected,)
        ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
        if not ok:
            raise MappingError(path, f"must be {_type_name(expected)}, got {value!r}")


def _build(d: Mapping[str, Any], *, default_name: str) -> ColumnMapping:
    """Validate a merged mapping section by section, in the order the keys are documented."""
    fmt = _format(d.get("format", {}))
    time = time_table(d.get("time", {}), fmt.header)
    angle = angle_tables(d.get("angle", {}), fmt.header)
    grf = load_tables(d.get("grf", {}), fmt.header, angle)
    leg_default = default_leg(d.get("leg"), angle)
    pattern = _name_pattern(d["name_pattern"]) if "name_pattern" in d else None
    files = texts(d.get("files", list(DEFAULT_FILES)), "files")
    if not files:
        raise MappingError("files", "must list at least one file pattern")
    return ColumnMapping(
        name=default_name,
        angle=angle,
        grf=grf,
        time_column=time.column,
        time_unit=time.unit,
        time_origin=time.origin,
        sample_rate_hz=time.sample_rate_hz,
        tolerance=time.tolerance,
        max_gap_s=time.max_gap_s,
        resample_hz=time.resample_hz,
        labels=_labels(d["labels"], fmt.header) if "labels" in d else None,
        files=files,
        recursive=bool(d.get("recursive", False)),
        delimiter=fmt.delimiter,
        comment=fmt.comment,
        header=fmt.header,
        skip_lines=fmt.skip_lines,
        decimal=fmt.decimal,
        exo_model=str(d.get("exo_model", "")),
        leg=leg_default,
        name_pattern=pattern,
        ignore_checks=ignored_checks(d.get("checks", {})),
        source=d,
    )


@dataclass(frozen=True, slots=True)
class _Format:
    """The validated ``format`` table."""

    delimiter: str | None
    comment: str | None
    header: bool
    skip_lines: int
    decimal: str


def _format(fmt: Mapping[str, Any]) -> _Format:
    """Validate the ``format`` table: delimiter, decimal separator, skipped lines, comment."""
    header = fmt.get("header", True)
    delimiter_text = fmt.get("delimiter", "auto")
    if delimiter_text not in DELIMITERS:
        raise MappingError(
            "format.delimiter", f"must be auto, ',', ';' or tab, got {delimiter_text!r}"
        )
    decimal = fmt.get("decimal", ".")
    if decimal not in (".", ","):
        raise MappingError("format.decimal", f"must be '.' or ',', got {decimal!r}")
    delimiter = DELIMITERS[delimiter_text]
    if decimal == "," and delimiter == ",":
        raise MappingError(
            "format.decimal", "',' cannot be both the decimal separator and delimiter"
        )
    skip_lines = fmt.get("skip_lines", 0)
    if skip_lines < 0:
        raise MappingError("format.skip_lines", f"must be 0 or more, got {skip_lines}")
    comment = fmt.get("comment", "#") or None
    return _Format(delimiter, comment, header, skip_lines, decimal)


def _name_pattern(text: str) -> re.Pattern[str]:
    """Compile ``name_pattern``; only the groups subject, trial and exo_model are known."""
    try:
        pattern = re.compile(text)
    except re.error as exc:
        raise MappingError("name_pattern", f"is not a valid regular expression ({exc})") from None
    unknown = set(pattern.groupindex) - {"subject", "trial", "exo_model"}
    if unknown:
        raise MappingError(
            "name_pattern",
            f"unknown group(s) {', '.join(sorted(unknown))}; use subject, trial, exo_model",
        )
    return pattern


def _labels(spec: Mapping[str, Any], header: bool) -> LabelSpec:
    if "column" not in spec:
        raise MappingError("labels.column", "missing; which column holds the ground truth?")
    kind = spec.get("kind", "modes")
    if kind not in ("modes", "markers"):
        raise MappingError("labels.kind", f"must be 'modes' or 'markers', got {kind!r}")
    modes = {m.value: m for m in MODES}
    for name, target in spec.get("modes", {}).items():
        modes[str(name)] = mode_name(target, f"labels.modes.{name}")
    markers = {t.value: t for t in TRANSITIONS}
    for name, target in spec.get("markers", {}).items():
        if not isinstance(target, str) or target not in {t.value for t in TRANSITIONS}:
            raise MappingError(
                f"labels.markers.{name}",
                f"must be one of {', '.join(t.value for t in TRANSITIONS)}, got {target!r}",
            )
        markers[str(name)] = Transition(target)
    return LabelSpec(
        column=column_value(spec["column"], "labels.column", header),
        kind=kind,
        modes=modes,
        markers=markers,
        initial_mode=mode_name(spec.get("initial_mode", "walk"), "labels.initial_mode"),
        blank=texts(spec.get("blank", [""]), "labels.blank"),
    )
