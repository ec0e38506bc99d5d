"""Check and convert pipeline.yaml parameter values against a params dataclass.

Supported field types: ``bool``, ``int``, ``float`` (an int is accepted and converted),
``str``, ``pathlib.Path`` (a string, resolved against the pipeline's folder; the file or
folder must exist), ``Literal[...]``, ``X | None``, ``tuple[X, ...]``, ``tuple[X, Y]``,
``list[X]`` and ``dict[str, X]``. A YAML list is converted to a tuple for tuple fields.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal, Union


class ParamError(ValueError):
    """A parameter value does not fit its declared type."""


@dataclasses.dataclass(frozen=True)
class CommandLineValue:
    """A value given on the command line (``--set NODE.PARAM=VALUE``): its YAML reading and
    its text. A text parameter takes the text (``--set source.subject=007`` names subject
    "007", not the number 7); any other takes the YAML reading (``2``, ``0.5``, ``true``)."""

    parsed: Any
    text: str


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def convert(value: Any, tp: Any, where: str, base: Path) -> Any:
    """Convert one YAML value to field type ``tp``.

    Raises
    ------
    ParamError naming ``where``, the expected type and the observed value.
    FileNotFoundError for a Path that does not exist.
    """
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if isinstance(value, CommandLineValue):
        if origin in (Union, types.UnionType):
            if value.parsed is None and type(None) in args:
                return None
        elif tp is str or (origin is Literal and all(isinstance(a, str) for a in args)):
            value = value.text
        else:
            value = value.parsed
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return convert(value, arg, where, base)
            except ParamError as exc:
                errors.append(str(exc))
        raise ParamError(f"{where}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return value
        raise ParamError(f"{where}: expected one of {list(args)}, got {value!r}")
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is Path or (isinstance(tp, type) and issubclass(tp, Path)):
        if isinstance(value, str) and value:
            path = Path(value).expanduser()
            path = path if path.is_absolute() else (base / path)
            if not path.exists():
                raise FileNotFoundError(f"{where}: file not found: {path}")
            return path.resolve()
    elif origin is tuple:
        if isinstance(value, (list, tuple)):
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(convert(v, args[0], f"{where}[{i}]", base) for i, v in enumerate(value))
            if len(args) != len(value):
                raise ParamError(f"{where}: expected {len(args)} items ({_type_name(tp)}), got {len(value)}: {value!r}")
            return tuple(convert(v, a, f"{where}[{i}]", base) for i, (v, a) in enumerate(zip(value, args)))
    elif origin is list:
        if isinstance(value, list):
            return [convert(v, args[0] if args else Any, f"{where}[{i}]", base) for i, v in enumerate(value)]
    elif origin is dict:
        if isinstance(value, dict) and all(isinstance(k, str) for k in value):
            vt = args[1] if len(args) == 2 else Any
            return {k: convert(v, vt, f"{where}.{k}", base) for k, v in value.items()}
    else:
        raise ParamError(f"{where}: unsupported parameter type {_type_name(tp)} in the params dataclass")
    raise ParamError(f"{where}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")


def build_params(cls: type, values: dict[str, Any], where: str, base: Path) -> tuple[Any, list[str]]:
    """Instantiate params dataclass ``cls`` from YAML values over its defaults.

    Returns
    -------
    (instance or None, list of error messages); every problem is collected.
    """
    errors: list[str] = []
    try:
        hints = typing.get_type_hints(cls)
    except Exception as exc:  # a broken annotation in someone's params class
        return None, [f"{where}: cannot read the field types of {cls.__qualname__} ({exc})"]
    field_map = {f.name: f for f in dataclasses.fields(cls)}
    converted: dict[str, Any] = {}
    for name, value in values.items():
        if name not in field_map:
            errors.append(f"{where}: unknown parameter {name!r}; {cls.__qualname__} has {sorted(field_map)}")
            continue
        try:
            converted[name] = convert(value, hints.get(name, Any), f"{where}.{name}", base)
        except (ParamError, FileNotFoundError) as exc:
            errors.append(str(exc))
    for name, f in field_map.items():
        if name in values or not f.init:
            continue
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            errors.append(f"{where}: parameter {name!r} is required ({_type_name(hints.get(name, Any))})")
    if errors:
        return None, errors
    try:
        return cls(**converted), []
    except (TypeError, ValueError) as exc:
        return None, [f"{where}: {cls.__qualname__} rejected the values: {exc}"]


def params_to_plain(params: Any) -> dict[str, Any]:
    """A params instance as YAML-like plain data (paths as strings, tuples as lists)."""
    def plain(v: Any) -> Any:
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v
    return {f.name: plain(getattr(params, f.name)) for f in dataclasses.fields(params)}
