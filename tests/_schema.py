"""The JSON Schema check every test of a written gains file shares (``jsonschema``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema

from tuner.control.gains_format import SCHEMA_PATH

_VALIDATOR = jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text(encoding="utf-8")))


def assert_gains_schema(doc_or_path: dict[str, Any] | Path) -> dict[str, Any]:
    """Raise AssertionError listing every schema violation of a gains document or file;
    returns the document."""
    doc = (
        json.loads(Path(doc_or_path).read_text(encoding="utf-8"))
        if isinstance(doc_or_path, (str, Path))
        else doc_or_path
    )
    errors = [f"{list(e.absolute_path)}: {e.message}" for e in _VALIDATOR.iter_errors(doc)]
    assert not errors, "not a version-2 gains file:\n" + "\n".join(errors)
    return doc
