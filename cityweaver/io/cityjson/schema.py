"""Validation against the official CityJSON 2.0.2 JSON schemas shipped in ``schemas/``."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import jsonschema_rs

SCHEMA_DIR = Path(__file__).resolve().parents[2] / "schemas" / "cityjson-2.0.2"


@lru_cache(maxsize=2)
def _validator(name: str) -> jsonschema_rs.Validator:
    """Compiled validator for one of the self-contained ``*.min.schema.json`` files.

    jsonschema-rs (Rust) validates a whole city in milliseconds; the pure-Python jsonschema
    took minutes on the same 2.0.2 schema, whose CityObject ``oneOf`` is large.
    """
    doc = json.loads((SCHEMA_DIR / name).read_text(encoding="utf-8"))
    return jsonschema_rs.validator_for(doc)


def schema_errors(doc: dict[str, Any], max_errors: int = 20) -> list[str]:
    """Messages for the schema violations of a CityJSON document or a CityJSONFeature line."""
    name = "cityjsonfeature.min.schema.json" if doc.get("type") == "CityJSONFeature" \
        else "cityjson.min.schema.json"
    errors = []
    for err in _validator(name).iter_errors(doc):
        where = "/".join(str(p) for p in err.instance_path)
        errors.append(f"{where}: {err.message[:200]}")
        if len(errors) >= max_errors:
            break
    return errors


def check_indices(doc: dict[str, Any]) -> list[str]:
    """Vertex indices out of range: something the JSON schema cannot see."""
    n = len(doc.get("vertices", []))
    bad = []
    for oid, obj in doc.get("CityObjects", {}).items():
        for gi, g in enumerate(obj.get("geometry", []) or []):
            stack = [g.get("boundaries", [])]
            while stack:
                b = stack.pop()
                if isinstance(b, int):
                    if not 0 <= b < n:
                        bad.append(f"{oid}/geometry/{gi}: vertex index {b} of {n}")
                        break
                elif isinstance(b, list):
                    stack.extend(b)
    return bad


def validate_file(path: str | Path) -> list[str]:
    """All schema and index errors of a CityJSON or CityJSONSeq file (empty list = valid)."""
    text = Path(path).read_text(encoding="utf-8")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    try:
        docs = [json.loads(text)]
    except json.JSONDecodeError:
        docs = [json.loads(ln) for ln in lines]
    errors: list[str] = []
    for i, d in enumerate(docs):
        prefix = f"line {i + 1}: " if len(docs) > 1 else ""
        errors += [prefix + e for e in schema_errors(d) + check_indices(d)]
    return errors
