"""Parsing, dotted overrides and dict round trips for the frozen configuration dataclasses.

One rule set for every configuration (:mod:`model.config`, :mod:`model.train.train_config`,
:mod:`labels.config` and the label build's extras):

* ``int``: an int, or a string of one (``"3"``, ``" -1 "``, ``"3_000"``); floats, non-integral
  strings (``"3.5"``, ``"3.0"``) and booleans are refused.
* ``float``: an int or float, or a string of one (``"1e-4"``, ``"inf"``); booleans are refused.
* ``bool``: a bool, or ``true/false``, ``yes/no``, ``on/off``, ``1/0`` as a string (any case).
* ``str``: a string.
* ``tuple[T, ...]`` / ``tuple[A, B]``: a tuple or list, or comma-separated values in a string,
  optionally in ``()`` or ``[]``; ``""`` and ``"()"`` are the empty tuple, an empty item (``"1,,2"``,
  ``"1,"``) is refused, and a fixed-length tuple needs exactly its number of values.

A dotted override names a field by its path (``model.grid.voxel_size``). All overrides of one
dataclass are applied together, so fields that are only valid in combination (a grid's range and
voxel size) can be changed at once; a group may also be given a mapping of its fields, or, when its
class has a ``named`` constructor (``GridSpec.named``), a name (``grid=occ3d``). An unknown key is an
error that lists the keys that exist at that level.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Collection, Mapping
from typing import Any

__all__ = ["parse_value", "apply_overrides", "to_dict", "from_dict", "changed_keys"]

_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")


def parse_value(value: Any, hint: Any, key: str, what: str = "config") -> Any:
    """``value`` (a string or an already typed value) as the type ``hint``.

    Args:
        key: the dotted key, for messages; what: the kind of config, for messages.
    Raises:
        ValueError: the value does not parse to the type, or the type is not one of the rule set's.
    """
    if typing.get_origin(hint) is tuple:
        return _parse_tuple(value, typing.get_args(hint), key, what)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _TRUE:
            return True
        if isinstance(value, str) and value.strip().lower() in _FALSE:
            return False
        raise ValueError(f"{what} key {key!r} needs true/false (or yes/no, on/off, 1/0), got {value!r}")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, str):
            try:
                return int(value.strip().replace("_", ""))
            except ValueError:
                pass
        raise ValueError(f"{what} key {key!r} needs an integer, got {value!r}")
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value.strip())
            except ValueError:
                pass
        raise ValueError(f"{what} key {key!r} needs a number, got {value!r}")
    if hint is str:
        if isinstance(value, str):
            return value
        raise ValueError(f"{what} key {key!r} needs a string, got {value!r}")
    raise ValueError(f"{what} key {key!r} has a type ({hint}) that cannot be set")


def _parse_tuple(value: Any, args: tuple, key: str, what: str) -> tuple:
    if isinstance(value, str):
        text = value.strip().strip("()[]").strip()
        items: list[Any] = [v.strip() for v in text.split(",")] if text else []
        if any(not v for v in items):
            raise ValueError(f"{what} key {key!r} has an empty value in {value!r}")
    elif isinstance(value, (tuple, list)):
        items = list(value)
    else:
        raise ValueError(f"{what} key {key!r} needs comma-separated values, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
        types = [args[0]] * len(items)
    elif len(items) != len(args):
        raise ValueError(f"{what} key {key!r} needs {len(args)} comma-separated values, got {len(items)}: {value!r}")
    else:
        types = list(args)
    return tuple(parse_value(v, t, key, what) for v, t in zip(items, types))


def _fields(obj: Any, fixed: Collection[str], path: tuple[str, ...]) -> list[str]:
    """The settable field names of the dataclass ``obj`` found at ``path``."""
    return [f.name for f in dataclasses.fields(obj) if ".".join(path + (f.name,)) not in fixed]


def apply_overrides(cfg: Any, overrides: Mapping[str, Any] | None, what: str = "config", root: str = "",
                    fixed: Collection[str] = ()) -> Any:
    """A copy of the frozen dataclass tree ``cfg`` with dotted-key overrides applied.

    Args:
        overrides: ``{"model.num_gaussians": "2048", "model.grid": {"voxel_size": "1,1,1"}, ...}``.
        what: the kind of config, for messages (``"config"``, ``"train config"``).
        root: a name the keys may start with (``"train"``: ``train.lr`` and ``lr`` are the same key).
        fixed: dotted paths that cannot be overridden (they are reported as unknown keys).
    Raises:
        ValueError: unknown key (the message lists the known ones at that level), a key that names
            a group with a non-mapping value, a value that does not parse, or a dataclass that
            rejects its new field values (the message names its key).
    """
    changes: dict[tuple[str, ...], dict[str, Any]] = {}
    pending = list((overrides or {}).items())
    while pending:
        raw_key, value = pending.pop(0)
        key = raw_key[len(root) + 1:] if root and raw_key.startswith(root + ".") else raw_key
        shown = f"{root}.{key}" if root else key
        obj, path = cfg, ()
        parts = key.split(".")
        for depth, part in enumerate(parts):
            names = _fields(obj, fixed, path)
            if part not in names:
                raise ValueError(f"unknown {what} key {shown!r}: {type(obj).__name__} has no field {part!r} "
                                 f"(known: {', '.join(names)})")
            current, hint = getattr(obj, part), typing.get_type_hints(type(obj))[part]
            last = depth == len(parts) - 1
            if not last and not dataclasses.is_dataclass(current):
                raise ValueError(f"{what} key {shown!r}: {part!r} is a {hint} value, it has no sub-keys")
            if last and dataclasses.is_dataclass(current) and isinstance(value, str) and hasattr(type(current),
                                                                                               "named"):
                try:  # a group with named values (a grid: "occ3d") takes a name for all its fields at once
                    named = type(current).named(value.strip())
                except ValueError as exc:
                    raise ValueError(f"{what} key {shown!r}: {exc}") from None
                value = {f.name: getattr(named, f.name) for f in dataclasses.fields(named)}
            if last and dataclasses.is_dataclass(current):
                if not isinstance(value, Mapping):
                    sub = ", ".join(_fields(current, fixed, path + (part,)))
                    raise ValueError(f"{what} key {shown!r} names a group; set one of its fields ({sub})")
                pending[:0] = [(f"{raw_key}.{name}", v) for name, v in value.items()]
            elif last:
                changes.setdefault(path, {})[part] = parse_value(value, hint, shown, what)
            obj, path = current, path + (part,)
    # Deepest groups first, so that each dataclass is rebuilt once, with all its new fields at once.
    while changes:
        path = max(changes, key=len)
        updates = changes.pop(path)
        obj = cfg
        for part in path:
            obj = getattr(obj, part)
        try:
            new = dataclasses.replace(obj, **updates)
        except ValueError as exc:
            if not path:
                raise
            raise ValueError(f"{what} key {'.'.join(((root,) if root else ()) + path)!r}: {exc}") from exc
        if path:
            changes.setdefault(path[:-1], {})[path[-1]] = new
        else:
            cfg = new
    return cfg


def to_dict(obj: Any) -> Any:
    """A dataclass tree (or any part of it) as plain JSON-able data: dicts in field order, tuples as lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def from_dict(cls: Any, data: Any, what: str = "config", prefix: str = "") -> Any:
    """Inverse of :func:`to_dict` for the dataclass type ``cls``: values are parsed by the same rules.

    Missing fields take their defaults (a record from before a field existed still loads).

    Raises:
        ValueError: ``data`` is not a mapping, has keys ``cls`` does not, or a value does not parse.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} {prefix or 'root'} must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = set(data) - set(names)
    if unknown:
        raise ValueError(f"unknown {what} keys under {prefix or 'root'}: {sorted(unknown)} "
                         f"(known: {', '.join(names)})")
    kwargs = {}
    for name in names:
        if name not in data:
            continue
        key = f"{prefix}.{name}" if prefix else name
        if dataclasses.is_dataclass(hints[name]):
            kwargs[name] = from_dict(hints[name], data[name], what, key)
        else:
            kwargs[name] = parse_value(data[name], hints[name], key, what)
    return cls(**kwargs)


def changed_keys(old: Any, new: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """Where two configurations differ: ``[(dotted key, old value, new value), ...]`` in field order.

    ``old`` and ``new`` are dataclass trees of the same type, or their :func:`to_dict` forms; a
    group (a nested dataclass or mapping) is compared field by field, anything else as a whole.
    ``prefix`` starts every key (``"train"``: ``train.steps``).
    """
    old, new = to_dict(old), to_dict(new)
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out: list[tuple[str, Any, Any]] = []
        for name in list(old) + [n for n in new if n not in old]:
            key = f"{prefix}.{name}" if prefix else name
            out += changed_keys(old.get(name), new.get(name), key)
        return out
    return [] if old == new else [(prefix, old, new)]
