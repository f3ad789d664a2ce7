"""Output helpers shared by the CLI commands: JSON for machines, tables for people."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any


def to_jsonable(value: Any) -> Any:
    """Plain JSON types (numpy scalars and arrays included; NaN/inf become null)."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def print_json(data: Any) -> None:
    print(json.dumps(to_jsonable(data), indent=2))


def format_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if value is None:
        return "-"
    return str(value)


def print_table(rows: Sequence[Sequence[Any]], headers: Sequence[str]) -> None:
    """A plain aligned text table."""
    cells = [[str(h) for h in headers]] + [[format_value(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    for index, row in enumerate(cells):
        print(
            "  ".join(
                cell.rjust(width) if index else cell.ljust(width)
                for cell, width in zip(row, widths, strict=True)
            )
        )
        if index == 0:
            print("  ".join("-" * width for width in widths))


def print_mapping(data: Mapping[str, Any], title: str | None = None) -> None:
    """A two-column key/value table; nested mappings are flattened with dots."""

    def flatten(prefix: str, value: Any) -> Iterable[tuple[str, Any]]:
        if isinstance(value, Mapping):
            for key, inner in value.items():
                yield from flatten(f"{prefix}.{key}" if prefix else str(key), inner)
        else:
            yield prefix, value

    if title:
        print(title)
    items = list(flatten("", data))
    width = max((len(k) for k, _ in items), default=0)
    for key, value in items:
        print(f"  {key.ljust(width)}  {format_value(value)}")
