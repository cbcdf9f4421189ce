"""Controller gains as nested dataclasses, addressed by dotted paths ("pos.kp", "att.k6").

Every controller factory takes ``gains``: a dict of dotted-path overrides applied to
its default gains dataclass by ``with_overrides``; ``leaves`` lists the numeric
fields a ground station can read and tune (onboard/parameters.py exposes them as
MAVLink parameters). An unknown path or a non-numeric value is refused with a
ValueError naming it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any


def leaves(g: Any, prefix: str = "") -> dict[str, float]:
    """Dotted path -> value of every numeric (int/float, not bool) field, at any depth;
    tuples of numbers contribute ``path.0``, ``path.1``, ..."""
    out: dict[str, float] = {}
    for f in dataclasses.fields(g):
        v = getattr(g, f.name)
        path = prefix + f.name
        if dataclasses.is_dataclass(v):
            out.update(leaves(v, path + "."))
        elif isinstance(v, bool):
            continue
        elif isinstance(v, (int, float)):
            out[path] = v
        elif isinstance(v, tuple) and v and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            for k, x in enumerate(v):
                out[f"{path}.{k}"] = x
    return out


def with_overrides(g: Any, overrides: dict[str, Any] | None) -> Any:
    """A copy of dataclass ``g`` with dotted-path overrides applied."""
    if not overrides:
        return g
    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    names = {f.name: f for f in dataclasses.fields(g)}
    for path, value in overrides.items():
        head, _, rest = path.partition(".")
        if head not in names:
            raise ValueError(f"gain {path!r}: {type(g).__name__} has no field {head!r}")
        cur = getattr(g, head)
        if rest and dataclasses.is_dataclass(cur):
            nested.setdefault(head, {})[rest] = value
        elif rest and isinstance(cur, tuple):
            try:
                k = int(rest)
                cur_list = list(top.get(head, cur))
                cur_list[k] = _number(value, path)
            except (ValueError, IndexError):
                raise ValueError(f"gain {path!r}: bad index into {head}") from None
            top[head] = tuple(cur_list)
        elif rest:
            raise ValueError(f"gain {path!r}: {head} has no sub-fields")
        elif isinstance(cur, tuple):
            if not isinstance(value, (list, tuple)) or len(value) != len(cur):
                raise ValueError(f"gain {path!r}: expected {len(cur)} numbers")
            top[head] = tuple(_number(x, path) for x in value)
        elif isinstance(cur, str) or isinstance(cur, bool):
            if type(value) is not type(cur):
                raise ValueError(f"gain {path!r}: expected {type(cur).__name__}")
            top[head] = value
        elif dataclasses.is_dataclass(cur):
            if type(value) is not type(cur):
                raise ValueError(f"gain {path!r}: expected a {type(cur).__name__}")
            top[head] = value
        else:
            top[head] = type(cur)(_number(value, path)) if isinstance(cur, int) else _number(value, path)
    for head, sub in nested.items():
        top[head] = with_overrides(getattr(g, head), sub)
    return dataclasses.replace(g, **top)


def _number(v: Any, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"gain {path!r}: {v!r} is not a finite number")
    return float(v)


def gains_of(ctrl: Any) -> Any:
    """The gains dataclass a controller was built with (``gains`` or ``g``), or None."""
    for attr in ("gains", "g"):
        g = getattr(ctrl, attr, None)
        if g is not None and dataclasses.is_dataclass(g):
            return g
    return None
