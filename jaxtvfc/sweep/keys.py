"""The dotted-key grammar of sweep specs and command-line overrides.

A key names one scenario key exactly as a scenario file writes it: ``gains.kappa_g``,
``attack[0].bias``, ``formation.keyframes[1].shape``. :func:`parse_key` checks it against the
scenario declarations (:data:`jaxtvfc.scenario.SCHEMA`), :func:`set_key` writes a value into a
parsed scenario document, :func:`parse_value` is the one reading of a value typed on a command
line or in a filter ("a value is TOML, else bare text"), and :func:`parse_override` the
``KEY=VALUE`` of ``--set``-style overrides. :func:`key_unit` names the part of a scenario a key
is read with (the planner combines the keys of different units independently).
"""

from __future__ import annotations

import re
import tomllib
from typing import Any, Optional

from jaxtvfc.errors import SweepError, did_you_mean
from jaxtvfc.scenario import KEYFRAME_KEYS, SCHEMA

__all__ = ["parse_key", "set_key", "parse_value", "parse_override", "key_unit", "SECTION_UNITS"]

_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")

SECTION_UNITS = ("formation", "trajectory", "graph", "initial")
"""Sections whose keys the scenario loader reads together (a keyframe's ``reach`` defaults to the
previous ``leave``, ``period`` sets ``omega``, the weights follow the edges, ``offset`` moves
``x0``): each is one unit; an ``[[attack]]`` table is one unit; every other key is its own."""


def parse_key(key: str, field: str, extra_sections: tuple[str, ...] = ()) -> list[tuple[str, Optional[int]]]:
    """Split a scenario key (``attack[0].bias``, ``formation.keyframes[1].shape``) into segments.

    ``extra_sections`` are named beside the scenario sections when the section is unknown (the
    ``sweep`` of a spec override, which the caller handles before this).

    Raises:
        SweepError: on ``field`` if the key is malformed or names no scenario key (with the
            closest allowed name: "did you mean").
    """
    if not isinstance(key, str) or not key:
        raise SweepError(field, f"must be a scenario key such as 'gains.kappa_g', got {key!r}")
    segs = []
    for part in key.split("."):
        m = _SEGMENT.match(part)
        if not m:
            raise SweepError(field, f"malformed key {key!r} (segments look like name or name[index])")
        segs.append((m.group(1), None if m.group(2) is None else int(m.group(2))))
    section, idx = segs[0]
    if section not in SCHEMA:
        allowed = (*SCHEMA, *extra_sections)
        raise SweepError(field, f"unknown section {section!r} in {key!r}{did_you_mean(section, allowed)}; "
                         f"allowed: {', '.join(allowed)}")
    if section == "attack":
        if idx is None:
            raise SweepError(field, f"attack keys name their table: 'attack[0].{segs[1][0] if len(segs) > 1 else 'delta'}'")
    elif idx is not None:
        raise SweepError(field, f"section {section!r} is not a list: drop the [{idx}]")
    if len(segs) < 2:
        raise SweepError(field, f"{key!r} names a section, not a key")
    name, sub = segs[1]
    if name not in SCHEMA[section]:
        raise SweepError(field, f"unknown key {key!r}{did_you_mean(name, SCHEMA[section], key.rsplit('.', 1)[0] + '.')}; allowed in "
                         f"[{section}]: {', '.join(SCHEMA[section])}")
    if section == "formation" and name == "keyframes" and sub is not None and len(segs) == 3:
        if segs[2][0] not in KEYFRAME_KEYS or segs[2][1] is not None:
            raise SweepError(field, f"unknown keyframe key in {key!r}{did_you_mean(segs[2][0], KEYFRAME_KEYS)}; "
                             f"allowed: {', '.join(KEYFRAME_KEYS)}")
    elif sub is not None or len(segs) > 2:
        raise SweepError(field, f"malformed key {key!r}")
    return segs


def key_unit(key: str, attack_agents_swept: bool = False) -> tuple:
    """The unit of the scenario a (checked) key is read with: ``("attack", q)`` for a key of
    ``[[attack]]`` table q (``("attack",)`` for every table when some ``attack[q].agent`` is swept:
    the tables' rows then move), the section for :data:`SECTION_UNITS`, else the key itself."""
    (section, idx), (name, _) = parse_key(key, "key")[:2]
    if section == "attack":
        return ("attack",) if attack_agents_swept else ("attack", idx)
    if section in SECTION_UNITS:
        return (section,)
    return (f"{section}.{name}",)


def set_key(doc: dict, key: str, value: Any, field: str = "key") -> None:
    """Set a scenario key in a parsed scenario document (in place).

    ``attack[q]`` must name an existing ``[[attack]]`` table of the base scenario; other sections
    are created as needed.
    """
    segs = parse_key(key, field)
    (section, idx), (name, sub) = segs[0], segs[1]
    if section == "attack":
        tables = doc.get("attack", [])
        if isinstance(tables, dict):
            tables = doc["attack"] = [tables]
        assert idx is not None
        if idx >= len(tables):
            raise SweepError(field, f"{key!r}: the base scenario has {len(tables)} [[attack]] table(s) (attack[0]..)")
        tables[idx][name] = value
        return
    table = doc.setdefault(section, {})
    if not isinstance(table, dict):
        raise SweepError(field, f"[{section}] of the base scenario is not a table")
    if sub is None:
        table[name] = value
        return
    kfs = table.get("keyframes", [{"shape": "hexagon", "reach": 0.0}])
    if sub >= len(kfs):
        raise SweepError(field, f"{key!r}: the base scenario has {len(kfs)} formation keyframe(s)")
    table["keyframes"] = kfs
    kfs[sub][segs[2][0]] = value


def parse_value(raw: str) -> Any:
    """A value typed as text (a command line, a ``--where`` filter): TOML (``8``, ``[1, 2]``,
    ``"x"``, ``true``) when it parses as one, else the bare text, stripped (``cl``)."""
    raw = raw.strip()
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def parse_override(text: str, field: Optional[str] = None, extra_sections: tuple[str, ...] = ()) -> tuple[str, Any]:
    """``"gains.kappa_g=0.5"`` -> ``("gains.kappa_g", 0.5)`` (the value read by :func:`parse_value`).

    Hydra-style dotted overrides for the command line; strings may be written bare
    (``scenario.mode=cl``). The key is checked like a spec key; the value is checked when the
    scenario is built. A Hydra multirun list (``gains.kappa_f=1,2``) is refused with the way to
    sweep it: an override sets one value.

    Raises:
        SweepError: not ``KEY=VALUE``, an unknown key, or a comma list.
    """
    if "=" not in text:
        raise SweepError(field or text, f"{text!r} is not KEY=VALUE (e.g. gains.kappa_g=0.5)")
    key, raw = text.split("=", 1)
    key = key.strip()
    parse_key(key, field or key or "override", extra_sections)
    value = parse_value(raw)
    if isinstance(value, str) and value == raw.strip() and "," in value:  # bare text with commas
        items = [v.strip() for v in value.split(",")]
        raise SweepError(key, f"{raw.strip()!r} is a comma list; an override sets one value (a list value is "
                         f"written in brackets: {key}=[{', '.join(items)}]). To sweep {key} over "
                         f"{', '.join(items)}, write a sweep spec with [[sweep.grid]] key = \"{key}\", "
                         f"values = [{', '.join(items)}] and run jaxtvfc sweep (docs/sweep.md)")
    return key, value
