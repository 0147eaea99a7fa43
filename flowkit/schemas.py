"""The JSON schemas in ``schemas/`` as validators of user files, with messages that name the field and the fix.

``schemas/*.schema.json`` are the one source of truth for the structure of flowkit's input files (types,
required fields, ranges, enums, unknown keys, shapes of nested arrays): :func:`schema_problem` checks a
parsed file against one with ``jsonschema``'s ``Draft202012Validator`` and turns the most relevant
violation (``jsonschema.exceptions.best_match``) into a :class:`SchemaProblem` whose ``field`` is a JSON
path such as ``tools[1].box``, whose ``problem`` says what is wrong with the value, and whose ``expected``
is the ``description`` the schema gives that field. Callers put them into their own error type with the
file name (:mod:`flowkit.etl.prompts`, :mod:`flowkit.calib.stereo`). What a schema cannot say (a rotation
being orthonormal, a box being ordered) stays hand-written beside the call.
"""

from __future__ import annotations

import difflib
import json
import re
from dataclasses import dataclass
from functools import cache
from typing import Any

from flowkit.resources import data_dir


@cache
def load_schema(name: str) -> dict[str, Any]:
    """The parsed ``schemas/<name>.schema.json`` (read through :func:`flowkit.resources.data_dir`, so it works
    from a wheel too)."""
    return json.loads((data_dir("schemas") / f"{name}.schema.json").read_text(encoding="utf-8"))


@cache
def _validator(name: str) -> Any:
    import jsonschema

    schema = load_schema(name)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


@dataclass(frozen=True)
class SchemaProblem:
    """One violation of a schema, in words.

    ``field``: JSON path of the offending field (``tools[1].box``, ``left.K[2]``; ``<root>`` for the whole
    file). ``problem``: what is wrong (``"missing"``, ``"[1, 2] has 2 items but needs at least 4"``).
    ``expected``: the schema's description of the field ('' when it has none). ``keyword``: the schema
    keyword that failed (``required``, ``type``, ``minimum``, ``additionalProperties``, ...). ``others``:
    how many further violations the file has.
    """

    field: str
    problem: str
    expected: str
    keyword: str
    others: int = 0


def json_path(parts: Any) -> str:
    """``["tools", 1, "box"]`` -> ``tools[1].box``; ``[]`` -> ``<root>``."""
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out or "<root>"


def _resolve(schema: dict, node: Any) -> Any:
    while isinstance(node, dict) and "$ref" in node and node["$ref"].startswith("#/"):
        target: Any = schema
        for part in node["$ref"][2:].split("/"):
            target = target[part]
        # a sibling description next to the $ref wins over the target's
        node = {**target, **{k: v for k, v in node.items() if k != "$ref"}}
    return node


def _field_schema(schema: dict, parts: list) -> dict:
    """The sub-schema of the field at ``parts``, with the nearest description on the way down to it."""
    node = _resolve(schema, schema)
    description = ""
    for p in parts:
        if not isinstance(node, dict):
            return {"description": description}
        if isinstance(p, int):
            prefix = node.get("prefixItems", [])
            node = prefix[p] if p < len(prefix) else node.get("items", {})
        else:
            node = node.get("properties", {}).get(p, {})
        node = _resolve(schema, node)
        description = node.get("description", description) if isinstance(node, dict) else description
    return {**node, "description": node.get("description", description)} if isinstance(node, dict) else {}


_JSON_TYPES = {"object": "an object", "array": "a list", "string": "a string", "number": "a number",
               "integer": "an integer", "boolean": "true or false", "null": "null"}


def _short(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, float) else f"{value:g}"
    return text if len(text) <= 60 else text[:57] + "..."


def _items(n: int) -> str:
    return f"{n} item{'s' if n != 1 else ''}"


def _problem(err: Any, schema: dict) -> tuple[list, str, str]:
    """(path parts, problem, expected) of one ``jsonschema.ValidationError``."""
    parts = list(err.absolute_path)
    value, kw, want = err.instance, err.validator, err.validator_value
    if kw == "required":
        missing = next(k for k in want if k not in value)
        parts = [*parts, missing]
        return parts, "missing", _field_schema(schema, parts).get("description", "")
    if kw in ("additionalProperties", "unevaluatedProperties"):
        props = list(_field_schema(schema, parts).get("properties", {}))
        patterns = list(err.schema.get("patternProperties", {}))
        extra = next(k for k in value if k not in props and not any(re.search(p, k) for p in patterns))
        near = difflib.get_close_matches(str(extra), props, n=1, cutoff=0.6)
        hint = f"did you mean {near[0]!r}?" if near else f"valid keys: {', '.join(props)}"
        return [*parts, extra], f"unknown key {extra!r} ({hint})", ""
    expected = _field_schema(schema, parts).get("description", "")
    shown = _short(value)
    if kw == "type":
        types = [want] if isinstance(want, str) else list(want)
        return parts, f"{shown} is not {' or '.join(_JSON_TYPES.get(t, t) for t in types)}", expected
    if kw == "const":
        return parts, f"is {shown}, not {_short(want)}", expected
    if kw == "enum":
        return parts, f"is {shown}, not one of {', '.join(_short(w) for w in want)}", expected
    if kw in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"):
        rel = {"minimum": "below the minimum", "exclusiveMinimum": "not above", "maximum": "above the maximum",
               "exclusiveMaximum": "not below"}[kw]
        return parts, f"{shown} is {rel} {want:g}", expected
    if kw == "minItems":
        return parts, f"{shown} has {_items(len(value))} but needs at least {want}", expected
    if kw == "maxItems":
        return parts, f"{shown} has {_items(len(value))} but allows at most {want}", expected
    if kw in ("anyOf", "oneOf") and isinstance(value, list):
        return parts, f"{shown} has {_items(len(value))}, a length this field does not take", expected
    if kw in ("minLength", "pattern"):
        return parts, f"{shown} is not a valid value", expected
    return parts, err.message, expected


def schema_problem(instance: Any, name: str) -> SchemaProblem | None:
    """The most relevant violation of ``schemas/<name>.schema.json`` by ``instance`` (a parsed JSON file), or
    None when it conforms. The shallowest violation wins (``jsonschema.exceptions.best_match``: a missing
    ``object`` is reported before a bad point inside it), and an unknown key before a missing one of the same
    object (``"point"`` for ``"points"``: the misspelling is the fix); ``others`` counts the rest."""
    from jsonschema.exceptions import best_match

    errors = list(_validator(name).iter_errors(instance))
    if not errors:
        return None
    err = best_match(errors)
    others = len(errors) - 1
    if err.validator == "required":  # a misspelled key is also a missing one: name the misspelling
        unknown = next((e for e in errors if e.validator == "additionalProperties"
                        and list(e.absolute_path) == list(err.absolute_path)), None)
        if unknown is not None:
            err, others = unknown, others - 1  # the missing key is the same mistake
    parts, problem, expected = _problem(err, load_schema(name))
    return SchemaProblem(field=json_path(parts), problem=problem, expected=expected, keyword=err.validator,
                         others=others)
