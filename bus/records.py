"""Strict construction of frozen dataclasses from plain mappings (decoded JSON or TOML).

One mechanism serves both the wire messages and the configuration files, so a message
field and a config key are checked by the same rules: unknown keys are refused, every
required field must be present, and each value must have its declared type and shape.
Converters are compiled once per class because message decoding sits on the tick path.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, get_args, get_origin, get_type_hints

import numpy as np

from bus.errors import ConfigError


@dataclasses.dataclass(frozen=True, slots=True)
class Shape:
    """Shape of an array field; a str dimension is the length of the named sibling field."""

    dims: tuple[int | str, ...]
    dtype: type = np.float64

    def __init__(self, *dims: int | str, dtype: type = np.float64) -> None:
        object.__setattr__(self, "dims", dims)
        object.__setattr__(self, "dtype", dtype)


Converter = Callable[[Any, str], Any]
_MISSING = dataclasses.MISSING


def describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _float(value: Any, where: str) -> float:
    if value is None:  # JSON has no NaN: encoders write non-finite numbers as null
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {describe(value)}")
    return float(value)


def _int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where}: expected an integer, got {describe(value)}")
    return value


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {describe(value)}")
    return value


def _str(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {describe(value)}")
    return value


def build_as(error: type[Exception], cls: type, data: Any, where: str) -> Any:
    """`build`, raising `error` (e.g. ContractError for a policy or adversary contract) instead of ConfigError."""
    try:
        return build(cls, data, where)
    except ConfigError as exc:
        raise error(str(exc)) from None


def load_toml(path: Path | str, what: str, error: type[Exception] = ConfigError) -> dict[str, Any]:
    """A TOML file (a config, a contract: `what` names it in the errors) as a plain mapping, refused as `error` if it
    cannot be read, is not TOML, or holds a number that is not finite. TOML has `nan` and `inf` literals; no value
    of a config or contract may be one (a NaN stand pose or gain, an infinite envelope), and most range checks
    written as comparisons would let a NaN through, so they are refused here, once, for every file."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read the {what} ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML ({exc})") from None
    if bad := _non_finite(doc, ""):
        raise error(f"{path}: {', '.join(bad)}: expected finite numbers (nan and inf are TOML numbers, but no value "
                    f"of a {what})")
    return doc


def _non_finite(value: Any, where: str) -> list[str]:
    if isinstance(value, float):
        return [] if math.isfinite(value) else [f"{where} = {value}"]
    if isinstance(value, dict):
        return [b for k, v in value.items() for b in _non_finite(v, f"{where}.{k}" if where else k)]
    if isinstance(value, list):
        return [b for i, v in enumerate(value) for b in _non_finite(v, f"{where}[{i}]")]
    return []


def table(doc: Mapping[str, Any], name: str, where: str, error: type[Exception] = ConfigError) -> Mapping[str, Any]:
    """The TOML table `[name]` of `doc`, which must be there and be a table."""
    if name not in doc:
        raise error(f"{where}: missing required section [{name}]")
    if not isinstance(doc[name], Mapping):
        raise error(f"{where} [{name}]: expected a table, got {doc[name]!r}")
    return doc[name]


def require(ok: bool, field: str, expected: str, got: Any) -> None:
    """For `__post_init__` checks: `build` turns the ValueError into "<where>.<field>: expected …, got …"."""
    if not ok:
        raise ValueError(f"{field}: expected {expected}, got {got!r}")


def _numbers_only(value: Any) -> bool:
    """Every element, at any depth, a number or None (JSON null): numpy's float conversion would also take the
    strings "25" and "1e2" and the booleans true and false."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "fiu" or (value.dtype.kind == "O" and _numbers_only(value.tolist()))
    for x in value:
        if x is None or (isinstance(x, (int, float)) and not isinstance(x, bool)):
            continue
        if not (isinstance(x, (list, tuple, np.ndarray)) and _numbers_only(x)):
            return False
    return True


def _array(shape: Shape) -> Converter:
    def convert(value: Any, where: str) -> np.ndarray:
        if not isinstance(value, (list, tuple, np.ndarray)):
            raise ConfigError(f"{where}: expected an array, got {describe(value)}")
        try:
            if shape.dtype is np.float64:
                if not _numbers_only(value):
                    raise ValueError("elements that are not numbers")
                arr = np.array(value, dtype=np.float64)  # null -> nan
            else:
                arr = np.array(value)
                if arr.size and arr.dtype != shape.dtype:
                    raise ValueError(f"elements of type {arr.dtype}")
                arr = arr.astype(shape.dtype)
        except (TypeError, ValueError) as exc:
            raise ConfigError(
                f"{where}: expected an array of {shape.dtype.__name__}, got {describe(value)} ({exc})"
            ) from None
        return arr

    return convert


def _converter(hint: Any) -> tuple[Converter, Shape | None]:
    origin = get_origin(hint)
    if origin is Annotated:
        base, *meta = get_args(hint)
        shape = next((m for m in meta if isinstance(m, Shape)), None)
        if shape is None or base is not np.ndarray:
            raise TypeError(f"unsupported annotation {hint!r}")
        return _array(shape), shape
    if hint is float:
        return _float, None
    if hint is bool:
        return _bool, None
    if hint is int:
        return _int, None
    if hint is str:
        return _str, None
    if origin is Literal:
        choices = get_args(hint)

        def literal(value: Any, where: str) -> Any:
            if value not in choices:
                raise ConfigError(f"{where}: expected one of {list(choices)}, got {describe(value)}")
            return value

        return literal, None
    if origin in (types.UnionType, typing.Union):
        args = [a for a in get_args(hint) if a is not type(None)]
        if len(args) != 1:
            raise TypeError(f"unsupported union {hint!r}")
        inner, _ = _converter(args[0])
        return (lambda value, where: None if value is None else inner(value, where)), None
    if origin is tuple:
        args = get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            length, items = None, [_converter(args[0])[0]]
        elif args and Ellipsis not in args:  # fixed length, e.g. a (low, high) range
            length, items = len(args), [_converter(a)[0] for a in args]
        else:
            raise TypeError(f"unsupported tuple {hint!r}")

        def sequence(value: Any, where: str) -> tuple:
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{where}: expected a list, got {describe(value)}")
            if length is not None and len(value) != length:
                raise ConfigError(f"{where}: expected a list of {length} values, got {describe(value)}")
            return tuple((items[i] if length else items[0])(v, f"{where}[{i}]") for i, v in enumerate(value))

        return sequence, None
    if origin is dict:
        key_t, val_t = get_args(hint)
        if key_t is not str:
            raise TypeError(f"only str-keyed dicts are supported, got {hint!r}")
        item, _ = _converter(val_t)

        def mapping(value: Any, where: str) -> dict:
            if not isinstance(value, Mapping):
                raise ConfigError(f"{where}: expected a table, got {describe(value)}")
            return {_str(k, where): item(v, f"{where}.{k}") for k, v in value.items()}

        return mapping, None
    if dataclasses.is_dataclass(hint):
        return (lambda value, where: build(hint, value, where)), None
    raise TypeError(f"unsupported field type {hint!r}")


@functools.cache
def _compiled(cls: type) -> tuple[tuple[str, Converter, Shape | None, Any, Any], ...]:
    hints = get_type_hints(cls, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        conv, shape = _converter(hints[f.name])
        out.append((f.name, conv, shape, f.default, f.default_factory))
    return tuple(out)


@functools.cache
def _known(cls: type) -> frozenset[str]:
    return frozenset(name for name, *_ in _compiled(cls))


def build(cls: type, data: Any, where: str) -> Any:
    """Build `cls` from a mapping, refusing unknown keys, missing fields and wrong types.

    `where` prefixes every error message, e.g. ``"configs/robots/a1.toml [sim]"``.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table of fields, got {describe(data)}")
    fields = _compiled(cls)
    known = _known(cls)
    unknown = [k for k in data if k not in known]
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; expected some of {sorted(known)}")
    values: dict[str, Any] = {}
    for name, conv, _shape, default, factory in fields:
        if name in data:
            try:  # the location is only formatted on error: decoding sits on the tick path
                values[name] = conv(data[name], name)
            except ConfigError as exc:
                raise ConfigError(f"{where}.{exc}") from None
        elif default is _MISSING and factory is _MISSING:
            raise ConfigError(f"{where}: missing required field {name!r}")
    for name, _conv, shape, *_ in fields:
        if shape is not None and name in values:
            expected = tuple(
                len(values[d]) if isinstance(d, str) and d in values else d for d in shape.dims
            )
            got = values[name].shape
            if any(isinstance(d, int) and d != g for d, g in zip(expected, got, strict=False)) or len(
                expected
            ) != len(got):
                raise ConfigError(f"{where}.{name}: expected shape {expected}, got {got}")
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


@functools.cache
def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def to_builtin(obj: Any) -> Any:
    """The inverse of `build` for encoding: nested dataclasses become dicts (arrays stay arrays)."""
    if hasattr(type(obj), "__dataclass_fields__"):
        return {name: to_builtin(getattr(obj, name)) for name in _field_names(type(obj))}
    if isinstance(obj, tuple):
        return [to_builtin(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_builtin(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray) and not obj.flags.c_contiguous:  # orjson needs C order
        return np.ascontiguousarray(obj)
    return obj


def json_schema(cls: type) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a dataclass as `build` accepts it."""
    hints = get_type_hints(cls, include_extras=True)
    props: dict[str, Any] = {}
    required = []
    for f in dataclasses.fields(cls):
        props[f.name] = _schema_of(hints[f.name])
        doc = f.metadata.get("doc")
        if doc:
            props[f.name]["description"] = doc
        if f.default is _MISSING and f.default_factory is _MISSING:
            required.append(f.name)
    schema = {"type": "object", "properties": props, "required": required, "additionalProperties": False}
    if cls.__doc__:
        schema["description"] = cls.__doc__.strip().splitlines()[0]
    return schema


def _schema_of(hint: Any) -> dict[str, Any]:
    origin = get_origin(hint)
    if origin is Annotated:
        _, *meta = get_args(hint)
        shape = next(m for m in meta if isinstance(m, Shape))
        item: dict[str, Any] = {"type": "boolean"} if shape.dtype is np.bool_ else {"type": ["number", "null"]}
        for dim in reversed(shape.dims):
            sized = {"minItems": dim, "maxItems": dim} if isinstance(dim, int) else {}
            item = {"type": "array", "items": item} | sized
        return item
    simple = {float: {"type": ["number", "null"]}, int: {"type": "integer"}, bool: {"type": "boolean"},
              str: {"type": "string"}}
    if hint in simple:
        return dict(simple[hint])
    if origin is Literal:
        return {"enum": list(get_args(hint))}
    if origin in (types.UnionType, typing.Union):
        args = [a for a in get_args(hint) if a is not type(None)]
        return {"anyOf": [_schema_of(args[0]), {"type": "null"}]}
    if origin is tuple:
        args = get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _schema_of(args[0])}
        return {"type": "array", "prefixItems": [_schema_of(a) for a in args], "items": False,
                "minItems": len(args)}
    if origin is dict:
        return {"type": "object", "additionalProperties": _schema_of(get_args(hint)[1])}
    if dataclasses.is_dataclass(hint):
        return json_schema(hint)
    raise TypeError(f"unsupported field type {hint!r}")
