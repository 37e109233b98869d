"""A small typed loader: plain YAML data into frozen dataclasses.

Every problem is collected with its field path (``geometry.sphere_radius:
must be > 0, got -0.3``) so that one run reports them all. Unknown keys
get a "did you mean". Field constraints live in the dataclass field
metadata:

``range``   (lo, hi) inclusive bounds, either may be None
``gt``      strict lower bound
``choices`` allowed values
``parse``   callable(value, path, errors) -> value, for special syntax

A float field refuses NaN and infinities in the conversion itself (they pass
any range test), whatever its constraints.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from typing import Any, Literal, get_args, get_origin, get_type_hints

_MISSING = object()


def spec(default=dataclasses.MISSING, *, doc="", **meta):
    """A dataclass field with constraints in its metadata."""
    meta = dict(meta, doc=doc)
    if isinstance(default, (list, dict)):
        raise TypeError("mutable default: use a tuple or default_factory")
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _show(value, limit: int = 60) -> str:
    """``repr(value)``, cut to ``limit`` characters (a pasted list stays one line)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 4] + " ..."


def _type_name(tp) -> str:
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    origin = get_origin(tp)
    if origin is tuple:
        return "a list"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    return str(tp)


def _convert(tp, value, path: str, errors: list[str]):
    """Convert ``value`` to type ``tp``; on failure append to errors and return _MISSING."""
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], value, path, errors)
        trial: list[str] = []
        for a in inner:
            out = _convert(a, value, path, trial)
            if out is not _MISSING and len(trial) == 0:
                return out
            trial.clear()
        errors.append(f"{path}: must be {' or '.join(_type_name(a) for a in inner)}, "
                      f"got {_show(value)}")
        return _MISSING
    if origin is Literal:
        choices = get_args(tp)
        if value in choices:
            return value
        close = difflib.get_close_matches(str(value), [str(c) for c in choices], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        errors.append(f"{path}: must be one of {', '.join(repr(c) for c in choices)}, "
                      f"got {_show(value)}{hint}")
        return _MISSING
    if dataclasses.is_dataclass(tp):
        return build(tp, value, path, errors)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            errors.append(f"{path}: must be a list, got {_show(value)}")
            return _MISSING
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                errors.append(f"{path}: must be a list of {len(args)} items, "
                              f"got {len(value)}")
                return _MISSING
            item_types = list(args)
        out = []
        n_err = len(errors)
        for i, (t, v) in enumerate(zip(item_types, value, strict=True)):
            out.append(_convert(t, v, f"{path}[{i}]", errors))
        return tuple(out) if len(errors) == n_err else _MISSING
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                out = float(value)
            except OverflowError:
                out = math.inf
            if math.isfinite(out):
                return out
            # NaN passes every < and > test: refuse it here, for every float field
            errors.append(f"{path}: must be a finite number, got {_show(value)}")
            return _MISSING
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is Any:
        return value
    errors.append(f"{path}: must be {_type_name(tp)}, got {_show(value)}")
    return _MISSING


def _check_constraints(f: dataclasses.Field, value, path: str, errors: list[str]) -> None:
    if value is None or isinstance(value, bool):
        return
    if isinstance(value, float) and not math.isfinite(value):
        errors.append(f"{path}: must be a finite number, got {value}")
        return
    rng = f.metadata.get("range")
    if rng is not None and isinstance(value, (int, float)):
        lo, hi = rng
        if lo is not None and value < lo:
            errors.append(f"{path}: must be >= {lo}, got {_show(value)}")
        if hi is not None and value > hi:
            errors.append(f"{path}: must be <= {hi}, got {_show(value)}")
    gt = f.metadata.get("gt")
    if gt is not None and isinstance(value, (int, float)) and not value > gt:
        errors.append(f"{path}: must be > {gt}, got {_show(value)}")


def build(cls, data, path: str, errors: list[str]):
    """Build dataclass ``cls`` from a mapping, appending every problem to ``errors``.

    Returns the instance, or ``_MISSING`` if anything under it was wrong.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        errors.append(f"{path or '<top>'}: must be a mapping, got {_show(data)}")
        return _MISSING
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = get_type_hints(cls)
    prefix = f"{path}." if path else ""
    n_err = len(errors)
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            errors.append(f"{prefix}{key}: unknown key{hint}")
    kwargs = {}
    for name, f in fields.items():
        fpath = prefix + name
        if name in data:
            raw = data[name]
            parse = f.metadata.get("parse")
            if parse is not None:
                value = parse(raw, fpath, errors)
            else:
                value = _convert(hints[name], raw, fpath, errors)
            if value is _MISSING:
                continue
            choices = f.metadata.get("choices")
            if choices is not None and value not in choices:
                errors.append(f"{fpath}: must be one of {choices}, got {_show(value)}")
                continue
            _check_constraints(f, value, fpath, errors)
            kwargs[name] = value
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            if dataclasses.is_dataclass(hints[name]):
                value = build(hints[name], {}, fpath, errors)
                if value is not _MISSING:
                    kwargs[name] = value
            else:
                errors.append(f"{fpath}: required")
    if len(errors) != n_err:
        return _MISSING
    return cls(**kwargs)


def to_plain(obj):
    """A dataclass tree back to plain lists and dicts (for JSON reports)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    return obj
