"""A small JSON-Schema subset validator, enough for the schemas in docs/schema.md (type, const, enum,
required, properties, additionalProperties, items, minimum, maximum, minLength, $ref to #/$defs), and
the schemas read from that document. Written here rather than adding the jsonschema dependency for
five keywords; the tests check every published record with it."""
from __future__ import annotations

import json
import math
import re
from typing import Any, Mapping

__all__ = ["schemas_from_markdown", "validate_json"]

_JSON_TYPES: dict[str, tuple[type, ...]] = {
    "object": (dict,), "array": (list,), "string": (str,), "boolean": (bool,),
    "number": (int, float), "integer": (int,), "null": (type(None),),
}


def _is_type(value: Any, name: str) -> bool:
    if name in ("number", "integer") and isinstance(value, bool):
        return False
    if name == "number" and isinstance(value, float) and not math.isfinite(value):
        return False  # JSON has no NaN/inf
    return isinstance(value, _JSON_TYPES[name])


def validate_json(instance: Any, schema: Mapping[str, Any], *, root: Mapping[str, Any] | None = None,
                  path: str = "$") -> list[str]:
    """Errors (empty list = valid) of ``instance`` against the supported JSON-Schema subset."""
    root = schema if root is None else root
    errors: list[str] = []
    if "$ref" in schema:
        ref = schema["$ref"]
        if not ref.startswith("#/"):
            return [f"{path}: unsupported $ref {ref!r}"]
        target: Any = root
        for part in ref[2:].split("/"):
            target = target[part]
        return validate_json(instance, target, root=root, path=path)
    if "const" in schema and instance != schema["const"]:
        errors.append(f"{path}: expected {schema['const']!r}, got {instance!r}")
    if "enum" in schema and instance not in schema["enum"]:
        errors.append(f"{path}: {instance!r} not in {schema['enum']!r}")
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_is_type(instance, t) for t in types):
            return errors + [f"{path}: expected {'/'.join(types)}, got {type(instance).__name__} {instance!r:.60}"]
    if isinstance(instance, (int, float)) and not isinstance(instance, bool):
        if "minimum" in schema and instance < schema["minimum"]:
            errors.append(f"{path}: {instance} < minimum {schema['minimum']}")
        if "maximum" in schema and instance > schema["maximum"]:
            errors.append(f"{path}: {instance} > maximum {schema['maximum']}")
    if isinstance(instance, str) and "minLength" in schema and len(instance) < schema["minLength"]:
        errors.append(f"{path}: string shorter than {schema['minLength']}")
    if isinstance(instance, dict):
        for req in schema.get("required", ()):
            if req not in instance:
                errors.append(f"{path}: missing required {req!r}")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for k, v in instance.items():
            if k in props:
                errors += validate_json(v, props[k], root=root, path=f"{path}.{k}")
            elif extra is False:
                errors.append(f"{path}: unexpected property {k!r}")
            elif isinstance(extra, Mapping):
                errors += validate_json(v, extra, root=root, path=f"{path}.{k}")
    if isinstance(instance, list) and "items" in schema:
        for i, v in enumerate(instance):
            errors += validate_json(v, schema["items"], root=root, path=f"{path}[{i}]")
    return errors


def schemas_from_markdown(text: str) -> dict[str, dict[str, Any]]:
    """The JSON Schemas of docs/schema.md: every ```json block whose object has an ``$id``."""
    out: dict[str, dict[str, Any]] = {}
    for block in re.findall(r"```json\n(.*?)```", text, flags=re.S):
        try:
            obj = json.loads(block)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict) and "$id" in obj:
            out[obj["$id"]] = obj
    return out
