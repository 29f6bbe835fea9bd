"""Configuration dataclasses -> command-line flags, ROS parameters and YAML files.

Every node and command of the project has ONE ``@dataclass`` config. Each field carries a docstring (the string
literal right after it, as in CleanRL's ``Args``); that docstring is the ``--help`` text of the flag and the
description of the ROS parameter. Validation lives in the dataclass's ``__post_init__`` and raises
:class:`~rm_msgs_py.errors.ConfigError` (use :func:`check_choice` / :func:`check_range`), so that a bad value
fails at start-up whichever way it came in (flag, YAML file, ``--ros-args -p``).

Supported field types: ``bool``, ``int``, ``float``, ``str`` and ``X | None`` of those, and ``tuple[int, ...]`` /
``tuple[float, ...]`` / ``tuple[str, ...]``. Nested dataclasses are flattened with a ``prefix`` by the caller.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import Any, TypeVar

from rm_msgs_py.errors import ConfigError

T = TypeVar("T")

__all__ = [
    "ConfigError",
    "check_choice",
    "check_range",
    "field_docs",
    "from_dict",
    "from_ros_parameters",
    "load_yaml",
    "parse_args",
    "to_dict",
    "add_arguments",
    "namespace_to_config",
]


# ----------------------------------------------------------------------------------------------------------
# validation helpers (used in every config's __post_init__)
# ----------------------------------------------------------------------------------------------------------
def check_choice(field: str, value: Any, choices: Iterable[Any]) -> None:
    """Raise ConfigError unless ``value`` is one of ``choices``; the message lists the valid ones."""
    choices = tuple(choices)
    if value not in choices:
        valid = ", ".join(repr(c) if not isinstance(c, str) else c for c in choices)
        raise ConfigError(f"invalid {field} {value!r}: expected one of {valid}")


def check_range(field: str, value: float, low: float | None = None, high: float | None = None) -> None:
    """Raise ConfigError unless ``low <= value <= high`` (either bound may be None)."""
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else low
        hi = "inf" if high is None else high
        raise ConfigError(f"invalid {field} {value!r}: expected a value in [{lo}, {hi}]")


# ----------------------------------------------------------------------------------------------------------
# introspection
# ----------------------------------------------------------------------------------------------------------
@cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring of every field of dataclass ``cls`` (and its dataclass bases), by field name."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass) or klass is object:
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        tree = ast.parse(source)
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:] + [None]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _fields(cls: type) -> tuple[dataclasses.Field, ...]:
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    return tuple(f for f in dataclasses.fields(cls) if f.init)


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    """``X | None`` -> (X, True); anything else -> (tp, False)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _coerce(cls: type, name: str, value: Any) -> Any:
    """Convert ``value`` (from YAML, a ROS parameter or a string) to the type of field ``name``."""
    tp, optional = _unwrap_optional(_hints(cls)[name])
    if value is None or (optional and isinstance(value, str) and value.lower() in ("", "none", "null")):
        if optional:
            return None
        raise ConfigError(f"invalid {name} None: a value of type {getattr(tp, '__name__', tp)} is required")
    try:
        if tp is bool:
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on"):
                return True
            if isinstance(value, str) and value.lower() in ("false", "0", "no", "off"):
                return False
            if isinstance(value, int) and value in (0, 1):
                return bool(value)
            raise ValueError
        if tp is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            return int(value)
        if tp is float:
            if isinstance(value, bool):
                raise ValueError
            return float(value)
        if tp is str:
            if not isinstance(value, str | int | float | Path):
                raise ValueError
            return str(value)
        if typing.get_origin(tp) is tuple:
            (elem, *_rest) = typing.get_args(tp)
            if isinstance(value, str):
                value = [v for v in value.replace(",", " ").split() if v]
            return tuple(_coerce_elem(elem, v) for v in value)
    except (TypeError, ValueError):
        expected = getattr(tp, "__name__", str(tp))
        raise ConfigError(f"invalid {name} {value!r}: expected a value of type {expected}") from None
    raise TypeError(f"field {name}: unsupported config type {tp!r}")


def _coerce_elem(elem: type, v: Any) -> Any:
    if elem is int and isinstance(v, float) and not v.is_integer():
        raise ValueError
    return elem(v)


# ----------------------------------------------------------------------------------------------------------
# dicts and YAML
# ----------------------------------------------------------------------------------------------------------
def to_dict(obj: Any) -> dict[str, Any]:
    """A plain dict of a config (tuples as lists), suitable for YAML/JSON and hyperparameter logging."""
    out = {}
    for f in _fields(type(obj)):
        v = getattr(obj, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def from_dict(cls: type[T], values: Mapping[str, Any], *, source: str = "configuration") -> T:
    """Build ``cls`` from a mapping; unknown keys fail with the list of valid keys."""
    names = [f.name for f in _fields(cls)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(unknown)} in {source}: expected keys of {cls.__name__}: {', '.join(names)}"
        )
    kwargs = {k: _coerce(cls, k, v) for k, v in values.items()}
    return cls(**kwargs)


def load_yaml(cls: type[T], path: str | Path, *, section: str | None = None) -> T:
    """Read a YAML file of ``key: value`` pairs (optionally under ``section:``) into ``cls``."""
    return from_dict(cls, _read_yaml(path, section), source=str(path))


def _read_yaml(path: str | Path, section: str | None) -> dict[str, Any]:
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist: expected a YAML file of key: value pairs")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a mapping of key: value pairs, got {type(data).__name__}")
    if section is not None:
        data = data.get(section, {}) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path}: section {section!r} must be a mapping")
    return data


# ----------------------------------------------------------------------------------------------------------
# argparse
# ----------------------------------------------------------------------------------------------------------
def _flag(name: str, prefix: str = "") -> str:
    return "--" + (prefix + name).replace("_", "-")


def add_arguments(parser: argparse.ArgumentParser, cls: type, *, prefix: str = "", defaults: Any = None) -> None:
    """Add one flag per field of ``cls`` to ``parser`` (``--field-name``), help = the field's docstring.

    Values stay unset (None) unless given, so that precedence flag > YAML > dataclass default can be applied
    by :func:`namespace_to_config`. ``defaults`` (an instance) only changes the defaults shown in ``--help``.
    """
    docs = field_docs(cls)
    group = parser.add_argument_group(cls.__name__, (cls.__doc__ or "").strip().splitlines()[0] or None)
    for f in _fields(cls):
        tp, optional = _unwrap_optional(_hints(cls)[f.name])
        default = getattr(defaults, f.name) if defaults is not None else _default(f)
        shown = "required" if default is dataclasses.MISSING else repr(default)
        help_text = f"{docs.get(f.name, '')} (default: {shown})".replace("%", "%%")
        kwargs: dict[str, Any] = {"dest": prefix + f.name, "default": None, "help": help_text}
        choices = f.metadata.get("choices")
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(tp) is tuple:
            kwargs["nargs"] = "+"
            kwargs["metavar"] = typing.get_args(tp)[0].__name__.upper()
        else:
            kwargs["metavar"] = "{" + ",".join(map(str, choices)) + "}" if choices else tp.__name__.upper()
        group.add_argument(_flag(f.name, prefix), **kwargs)


def namespace_to_config(
    cls: type[T], ns: argparse.Namespace, *, prefix: str = "", yaml_values: Mapping[str, Any] | None = None
) -> T:
    """Build ``cls`` from parsed flags (given ones win) over ``yaml_values`` over the dataclass defaults."""
    values: dict[str, Any] = dict(yaml_values or {})
    for f in _fields(cls):
        v = getattr(ns, prefix + f.name, None)
        if v is not None:
            values[f.name] = v
    return from_dict(cls, values)


def parse_args(
    cls: type[T], argv: Sequence[str] | None = None, *, description: str | None = None, prog: str | None = None
) -> T:
    """Parse a command line into ``cls``. ``--config FILE.yaml`` supplies values; flags override the file."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description=description or (cls.__doc__ or "").strip(),
    )
    parser.add_argument("--config", type=Path, default=None, help="YAML file of key: value pairs for these options; flags override it")
    add_arguments(parser, cls)
    ns = parser.parse_args(argv)
    try:
        yaml_values = _read_yaml(ns.config, None) if ns.config is not None else None
        return namespace_to_config(cls, ns, yaml_values=yaml_values)
    except ConfigError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")


# ----------------------------------------------------------------------------------------------------------
# ROS parameters
# ----------------------------------------------------------------------------------------------------------
def from_ros_parameters(node: Any, cls: type[T], *, overrides: Mapping[str, Any] | None = None) -> T:
    """Declare every field of ``cls`` as a ROS parameter of ``node`` and build the config from their values.

    Parameter names are the field names; descriptions are the field docstrings; values come from
    ``--ros-args -p name:=value`` or ``--params-file``. ``None`` defaults are declared as the empty string
    (ROS has no null). Raises ConfigError on an invalid value.
    """
    from rcl_interfaces.msg import ParameterDescriptor

    docs = field_docs(cls)
    values: dict[str, Any] = {}
    for f in _fields(cls):
        default = (overrides or {}).get(f.name, _default(f))
        if default is dataclasses.MISSING:
            raise ConfigError(f"{cls.__name__}.{f.name} has no default; pass it as a ROS parameter")
        ros_default = _to_ros_value(default, _hints(cls)[f.name])
        descriptor = ParameterDescriptor(description=docs.get(f.name, ""), dynamic_typing=True)
        param = node.declare_parameter(f.name, ros_default, descriptor)
        values[f.name] = _from_ros_value(param.value)
    return from_dict(cls, values, source=f"ROS parameters of node {node.get_name()}")


def _to_ros_value(value: Any, tp: Any) -> Any:
    """ROS has no null and no empty typed array: None and () are declared as the empty string."""
    if value is None or (isinstance(value, tuple) and not value):
        return ""
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, Path):
        return str(value)
    return value


def _from_ros_value(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return list(value)
    return value
