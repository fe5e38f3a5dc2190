"""Command-line values: one parser of ``--set`` assignments for every command.

``train --set SECTION.FIELD=VALUE`` changes a field of a preset section
(:func:`override`); ``keyposes --set FIELD=VALUE`` a field of the keypose settings
(:func:`override_fields`). Both parse the value by the field's declared type
(:func:`parse_value`) and name what is valid when something is not.
"""

from __future__ import annotations

import dataclasses
import math

from .config import SECTIONS, Preset

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def parse_value(text: str, annotation: str, where: str):
    """Parse ``text`` by a field's annotation string ('int', 'float', 'bool', 'str',
    'int | None', 'tuple[int, int]', 'tuple[str, ...]'); raise ValueError saying what was expected.

    Booleans: true/false, 1/0, yes/no, on/off. Tuples: comma-separated (numbers also as
    ``240x320``). Floats must be finite.
    """
    text = text.strip()
    ann = annotation.replace(" ", "")
    try:
        if ann.endswith("|None"):
            return None if text.lower() == "none" else parse_value(text, ann[:-len("|None")], where)
        if ann == "bool":
            if text.lower() not in _TRUE + _FALSE:
                raise ValueError
            return text.lower() in _TRUE
        if ann == "int":
            return int(text)
        if ann == "float":
            value = float(text)
            if not math.isfinite(value):
                raise ValueError
            return value
        if ann.startswith("tuple["):
            kinds = ann[len("tuple["):-1].split(",")
            sep = text if kinds[0] == "str" else text.replace("x", ",")
            items = [x.strip() for x in sep.split(",")]
            if kinds[-1] == "..." and items == [""]:
                return ()
            if any(not x for x in items):
                raise ValueError
            if kinds[-1] != "..." and len(items) != len(kinds):
                raise ValueError
            return tuple(parse_value(x, kinds[0], where) for x in items)
        if ann == "str":
            if not text:
                raise ValueError
            return text
    except ValueError:
        raise ValueError(f"{where}: cannot read {text!r} as {annotation} (booleans: true/false; tuples: "
                         f"comma-separated, e.g. 64,128,256 or 240x320; floats must be finite)") from None
    raise ValueError(f"{where}: fields of type {annotation} cannot be set from the command line")


def set_field(config, name: str, text: str, where: str, label: str | None = None):
    """A copy of the frozen dataclass ``config`` with field ``name`` parsed from ``text`` by its declared type.

    Unknown fields and unreadable values raise a ValueError (prefixed by ``where``) naming what is
    valid; ``label`` names the config in it (default: its class name).
    """
    return dataclasses.replace(config, **{name: parse_field(config, name, text, where, label)})


def parse_field(config, name: str, text: str, where: str, label: str | None = None):
    """The value of ``text`` for field ``name`` of the dataclass ``config``, by the field's declared type;
    errors as :func:`set_field`'s."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    if name not in fields:
        raise ValueError(f"{where}: {label or type(config).__name__} has no field {name!r}; valid: {', '.join(fields)}")
    annotation = fields[name].type if isinstance(fields[name].type, str) else fields[name].type.__name__
    return parse_value(text, annotation, where)


def split_assignment(item: str, dotted: bool) -> tuple[str, str, str]:
    """``'section.field=value'`` -> (section, field, value), or ``'field=value'`` -> ('', field, value)."""
    key, eq, text = str(item).partition("=")
    if dotted:
        section, dot, name = key.strip().partition(".")
        if not eq or not dot:
            raise ValueError(f"--set {item!r}: expected section.field=value, e.g. consistency.sigma_max=80")
        return section, name.strip(), text
    if not eq or not key.strip():
        raise ValueError(f"--set {item!r}: expected field=value, e.g. merge_gap=10")
    return "", key.strip(), text


def override_fields(config, assignments):
    """``config`` (any frozen config dataclass) with ``field=value`` assignments applied (``keyposes --set``)."""
    for item in assignments or ():
        _, name, text = split_assignment(item, dotted=False)
        config = set_field(config, name, text, f"--set {item!r}")
    return config


def override(preset: Preset, assignments, sections=SECTIONS) -> Preset:
    """Return ``preset`` with ``section.field=value`` assignments applied (``train --set``).

    Values are parsed by the field's declared type (:func:`parse_value`): ints, finite floats,
    booleans, ``None`` where the field allows it, tuples as comma-separated numbers
    (``policy.down_dims=64,128,256``; fixed-size ones such as ``policy.image_size=96x128``
    must have the right length). Sections outside ``sections``, unknown fields and unreadable
    values raise a ValueError naming what is valid. The changed preset keeps its name and
    the checkpoint stores the changed values, so such a run is never taken for one of the
    preset's own (:func:`bikc_lite.runs.load_or_train` compares whole presets).
    """
    changes: dict[str, dict] = {}
    for item in assignments or ():
        section, name, text = split_assignment(item, dotted=True)
        if section not in sections:
            raise ValueError(f"--set {item!r}: unknown section {section!r} here; valid: {', '.join(sections)}")
        changes.setdefault(section, {})[name] = parse_field(getattr(preset, section), name, text, f"--set {item!r}",
                                                            section)
    # one replace per section, so that fields checked together (consistency.training=cd with its
    # consistency.teacher) can be set in any order; a later assignment of the same field wins
    for section, values in changes.items():
        preset = preset.replace(**{section: dataclasses.replace(getattr(preset, section), **values)})
    return preset
