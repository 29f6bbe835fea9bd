"""Configuration dataclasses -> command-line flags, ROS parameters and YAML files.

Every node and command of the project has ONE ``@dataclass`` config. Each field carries a docstring (the string
literal right after it, as in CleanRL's ``Args``); that docstring is the ``--help`` text of the flag and the
description of the ROS parameter. Validation lives in the dataclass's ``__post_init__`` and raises
:class:`~rm_msgs_py.errors.ConfigError` (use :func:`check_choice` / :func:`check_range`), so that a bad value
fails at start-up whichever way it came in (flag, YAML file, ``--ros-args -p``).

Configs nest: a field declared with :func:`section` holds another config dataclass. Its fields are reachable
the same way at every level, by their dotted path: the flag ``--ppo.learning-rate``, the YAML key
``learning_rate`` under ``ppo:``, the ROS parameter ``ppo.learning_rate`` (a ROS parameter file nests it the
same way as the YAML file). A bad value in a section is reported with its path (``invalid ppo.learning_rate
-1.0: ...``).

Supported field types: ``bool``, ``int``, ``float``, ``str`` and ``X | None`` of those, ``tuple[int, ...]`` /
``tuple[float, ...]`` / ``tuple[str, ...]``, and sections.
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

import yaml

from rm_msgs_py.errors import ConfigError

T = TypeVar("T")

__all__ = [
    "ConfigError",
    "Option",
    "add_arguments",
    "check_choice",
    "check_range",
    "dump_yaml",
    "field_docs",
    "from_dict",
    "from_ros_parameters",
    "linked_options",
    "namespace_to_config",
    "options",
    "parse_args",
    "qualify",
    "read_yaml",
    "section",
    "to_dict",
    "to_ros_parameters",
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
# sections (nested configs)
# ----------------------------------------------------------------------------------------------------------
def section(cls: type, *, linked: Iterable[str] = (), note: str = "") -> Any:
    """A field holding the config dataclass ``cls`` as a section of the enclosing config.

    ``linked``: fields of ``cls`` that the enclosing config fills in from its own fields when it composes its
    parts; they are no options of the section (no flag, no YAML key), so that each value has one way in.
    ``note`` says where they come from (it is part of the error for a linked key given anyway).
    """
    linked = tuple(linked)
    names = {f.name for f in dataclasses.fields(cls)}
    missing = sorted(set(linked) - names)
    if missing:
        raise TypeError(f"section({cls.__name__}): linked field(s) {', '.join(missing)} do not exist")
    return dataclasses.field(default_factory=cls, metadata={"section": cls, "linked": linked, "note": note})


def _section_cls(f: dataclasses.Field) -> type | None:
    return f.metadata.get("section")


@dataclasses.dataclass(frozen=True)
class Option:
    """One leaf option of a (nested) config: a field of ``owner`` at the dotted ``path``."""

    path: tuple[str, ...]
    owner: type
    field: dataclasses.Field

    @property
    def name(self) -> str:
        """The dotted name: YAML path, ROS parameter name and argparse dest (``ppo.learning_rate``)."""
        return ".".join(self.path)

    @property
    def flag(self) -> str:
        """The command-line flag (``--ppo.learning-rate``)."""
        return "--" + ".".join(p.replace("_", "-") for p in self.path)

    @property
    def help(self) -> str:
        return field_docs(self.owner).get(self.field.name, "")


@cache
def options(cls: type) -> tuple[Option, ...]:
    """Every leaf option of ``cls``, sections expanded (their linked fields left out), in declaration order."""
    out: list[Option] = []

    def walk(klass: type, path: tuple[str, ...], skip: tuple[str, ...]) -> None:
        for f in _fields(klass):
            if f.name in skip:
                continue
            sub = _section_cls(f)
            if sub is not None:
                walk(sub, (*path, f.name), tuple(f.metadata.get("linked", ())))
            else:
                out.append(Option((*path, f.name), klass, f))

    walk(cls, (), ())
    return tuple(out)


@cache
def linked_options(cls: type) -> tuple[tuple[str, str], ...]:
    """(dotted name, note) of every linked field of the sections of ``cls``: names that look like options but
    are filled in by the enclosing config (a flag or key naming one fails with the note)."""
    out: list[tuple[str, str]] = []

    def walk(klass: type, path: tuple[str, ...]) -> None:
        for f in _fields(klass):
            sub = _section_cls(f)
            if sub is None:
                continue
            for name in f.metadata.get("linked", ()):
                out.append((".".join((*path, f.name, name)), _linked_note(klass, path, f, name, flag=True)))
            walk(sub, (*path, f.name))

    walk(cls, ())
    return tuple(out)


def _flag_of(name: str) -> str:
    return "--" + ".".join(p.replace("_", "-") for p in name.split("."))


def _linked_note(
    parent: type, path: tuple[str, ...], f: dataclasses.Field, name: str, flag: bool = False
) -> str:
    """Where linked field ``name`` of section ``f`` comes from: the parent's field of that name if there is one
    (that option; ``flag``: with its flag), else the section's note."""
    own = {g.name for g in _fields(parent) if _section_cls(g) is None}
    if name in own:
        option = ".".join((*path, name))
        return f"the option {option}" + (f" ({_flag_of(option)})" if flag else "")
    return f.metadata.get("note") or f"the fields of {parent.__name__}"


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


def _coerce(cls: type, name: str, value: Any, where: str = "") -> Any:
    """Convert ``value`` (from YAML, a ROS parameter or a string) to the type of field ``name``."""
    label = where + name
    tp, optional = _unwrap_optional(_hints(cls)[name])
    if value is None or (optional and isinstance(value, str) and value.lower() in ("", "none", "null")):
        if optional:
            return None
        raise ConfigError(f"invalid {label} None: a value of type {getattr(tp, '__name__', tp)} is required")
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
        raise ConfigError(f"invalid {label} {value!r}: expected a value of type {expected}") from None
    raise TypeError(f"field {name}: unsupported config type {tp!r}")


def _coerce_elem(elem: type, v: Any) -> Any:
    if elem is int and isinstance(v, float) and not v.is_integer():
        raise ValueError
    return elem(v)


def qualify(exc: ConfigError, cls: type, where: str) -> ConfigError:
    """``exc`` raised by the ``__post_init__`` of section ``where`` (``"ppo."``), with the section path in it:
    ``invalid learning_rate ...`` -> ``invalid ppo.learning_rate ...``; other texts get ``ppo: `` in front."""
    text = str(exc)
    for f in _fields(cls):
        if text.startswith(f"invalid {f.name} "):
            return ConfigError(f"invalid {where}{text.removeprefix('invalid ')}")
    return ConfigError(f"{where[:-1]}: {text}")


# ----------------------------------------------------------------------------------------------------------
# dicts and YAML
# ----------------------------------------------------------------------------------------------------------
def to_dict(obj: Any, *, linked: bool = True) -> dict[str, Any]:
    """A plain (nested) dict of a config (tuples as lists), suitable for YAML/JSON and hyperparameter logging.

    ``linked=False`` leaves out the linked fields of sections (what :func:`dump_yaml` shows: the options)."""
    out = {}
    for f in _fields(type(obj)):
        v = getattr(obj, f.name)
        if _section_cls(f) is not None:
            sub = to_dict(v, linked=linked)
            if not linked:
                for name in f.metadata.get("linked", ()):
                    sub.pop(name, None)
            out[f.name] = sub
        else:
            out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def from_dict(
    cls: type[T], values: Mapping[str, Any], *, source: str = "configuration", _where: str = ""
) -> T:
    """Build ``cls`` from a (nested) mapping; unknown keys fail with the list of valid keys."""
    fields = {f.name: f for f in _fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(_where + u for u in unknown)} in {source}: expected keys of "
            f"{cls.__name__}: {', '.join(fields)}"
        )
    kwargs = {
        name: _coerce(cls, name, value, _where)
        for name, value in values.items()
        if _section_cls(fields[name]) is None
    }
    scalars = {f.name: kwargs.get(f.name, _default(f)) for f in fields.values() if _section_cls(f) is None}
    deferred: list[ConfigError] = []
    for name, f in fields.items():
        sub = _section_cls(f)
        if sub is None or (name not in values and not f.metadata.get("linked")):
            continue
        value = values.get(name)
        value = {} if value is None else value
        if not isinstance(value, Mapping):
            raise ConfigError(
                f"invalid {_where}{name} {value!r} in {source}: expected a section (a mapping of key: value pairs "
                f"of {sub.__name__})"
            )
        linked = [k for k in f.metadata.get("linked", ()) if k in value]
        if linked:
            path = tuple(p for p in _where.split(".") if p)
            raise ConfigError(
                f"{_where}{name}.{linked[0]} in {source}: no option of section {name}: it is set from "
                f"{_linked_note(cls, path, f, linked[0])}; set it there instead"
            )
        # a linked field takes the value of the enclosing config's field of the same name, if there is one, so
        # that the section is checked with it (the enclosing config composes the rest: see section())
        seeded = {
            k: scalars[k]
            for k in f.metadata.get("linked", ())
            if k in scalars and scalars[k] is not dataclasses.MISSING
        }
        try:
            kwargs[name] = from_dict(sub, {**seeded, **value}, source=source, _where=f"{_where}{name}.")
        except ConfigError as exc:
            if not seeded:
                raise
            try:  # the section's own values are fine: the enclosing config's value is wrong; it says so below
                kwargs[name] = from_dict(sub, value, source=source, _where=f"{_where}{name}.")
            except ConfigError:
                raise exc from None
            deferred.append(exc)
    try:
        obj = cls(**kwargs)
    except ConfigError as exc:
        if not _where:
            raise
        raise qualify(exc, cls, _where) from None
    if deferred:
        raise deferred[0]
    return obj


def read_yaml(path: str | Path, section: str | None = None) -> dict[str, Any]:
    """The mapping in YAML file ``path`` (or in its ``section:``); ConfigError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist: expected a YAML file of key: value pairs")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"config file {path}: expected a mapping of key: value pairs, got {type(data).__name__}"
        )
    if section is not None:
        data = data.get(section, {}) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path}: section {section!r} must be a mapping")
    return data


def dump_yaml(obj: Any) -> str:
    """The config as YAML, one key per option (sections nested, linked fields left out): what ``--show-config``
    prints, and what ``--config`` reads back into the same config."""
    return yaml.safe_dump(to_dict(obj, linked=False), sort_keys=False)


def _merge(base: dict[str, Any], path: Sequence[str], value: Any) -> None:
    for key in path[:-1]:
        nxt = base.get(key)
        if not isinstance(nxt, dict):
            nxt = base[key] = {} if nxt is None else dict(nxt) if isinstance(nxt, Mapping) else nxt
        base = nxt
    base[path[-1]] = value


def deep_update(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``top``'s values on top, section by section (a copy; neither is changed)."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_update(out[key], value)
        else:
            out[key] = value
    return out


# ----------------------------------------------------------------------------------------------------------
# argparse
# ----------------------------------------------------------------------------------------------------------
def add_arguments(
    parser: argparse.ArgumentParser, cls: type, *, prefix: str = "", defaults: Any = None
) -> None:
    """Add one flag per option of ``cls`` to ``parser`` (``--field-name``; ``--section.field-name`` for the
    fields of a section), help = the field's docstring; one argument group per section.

    Values stay unset (None) unless given, so that precedence flag > YAML > dataclass default can be applied
    by :func:`namespace_to_config`. ``defaults`` (an instance) only changes the defaults shown in ``--help``.
    ``prefix`` is put in front of every flag and dest (``prefix="ppo_"``: ``--ppo-learning-rate``).
    """
    groups: dict[tuple[str, ...], Any] = {}
    for opt in options(cls):
        key = opt.path[:-1]
        if key not in groups:
            owner = opt.owner
            title = ".".join(key) + f" ({owner.__name__})" if key else owner.__name__
            doc = (owner.__doc__ or "").strip().splitlines()
            groups[key] = parser.add_argument_group(title, doc[0] if doc else None)
        f = opt.field
        tp, _optional = _unwrap_optional(_hints(opt.owner)[f.name])
        default = _default(f)
        if defaults is not None:
            default = defaults
            for p in opt.path:
                default = getattr(default, p)
        shown = "required" if default is dataclasses.MISSING else repr(default)
        help_text = f"{opt.help} (default: {shown})".replace("%", "%%")
        kwargs: dict[str, Any] = {"dest": prefix + opt.name, "default": None, "help": help_text}
        choices = f.metadata.get("choices")
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(tp) is tuple:
            kwargs["nargs"] = "+"
            kwargs["metavar"] = typing.get_args(tp)[0].__name__.upper()
        else:
            kwargs["metavar"] = "{" + ",".join(map(str, choices)) + "}" if choices else tp.__name__.upper()
        flag = "--" + prefix.replace("_", "-") + opt.flag.removeprefix("--")
        groups[key].add_argument(flag, **kwargs)
    for name, _note in linked_options(cls):  # hidden: they fail with the option to use instead
        parser.add_argument(
            "--" + prefix.replace("_", "-") + _flag_of(name)[2:], dest=_LINKED + prefix + name, nargs="*",
            default=None, help=argparse.SUPPRESS,
        )  # fmt: skip


_LINKED = "linked:"


def given_values(cls: type, ns: argparse.Namespace, *, prefix: str = "") -> dict[str, Any]:
    """The options of ``cls`` given on the command line, as a nested mapping (sections as sub-mappings).

    A flag of a linked field fails here, naming where that value comes from."""
    for name, note in linked_options(cls):
        if getattr(ns, _LINKED + prefix + name, None) is not None:
            flag = "--" + prefix.replace("_", "-") + _flag_of(name)[2:]
            raise ConfigError(
                f"{flag} is no option: {name} is set from {note or 'the enclosing configuration'}"
            )
    values: dict[str, Any] = {}
    for opt in options(cls):
        v = getattr(ns, prefix + opt.name, None)
        if v is not None:
            _merge(values, opt.path, v)
    return values


def namespace_to_config(
    cls: type[T], ns: argparse.Namespace, *, prefix: str = "", yaml_values: Mapping[str, Any] | None = None
) -> T:
    """Build ``cls`` from parsed flags (given ones win) over ``yaml_values`` over the dataclass defaults."""
    values = deep_update(dict(yaml_values or {}), given_values(cls, ns, prefix=prefix))
    return from_dict(cls, values)


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config FILE.yaml`` and ``--show-config``, the two flags of every command built from a config."""
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML file of these options (sections nested: ppo: {learning_rate: 3e-4}); flags override it",
    )
    parser.add_argument(
        "--show-config",
        action="store_true",
        help="print the composed configuration as YAML (what --config reads back) and exit",
    )


def parse_args(
    cls: type[T],
    argv: Sequence[str] | None = None,
    *,
    description: str | None = None,
    prog: str | None = None,
) -> T:
    """Parse a command line into ``cls``. ``--config FILE.yaml`` supplies values; flags override the file;
    ``--show-config`` prints the result as YAML and exits."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description=description or (cls.__doc__ or "").strip(),
    )
    add_config_arguments(parser)
    add_arguments(parser, cls)
    ns = parser.parse_args(argv)
    try:
        yaml_values = read_yaml(ns.config) if ns.config is not None else None
        cfg = namespace_to_config(cls, ns, yaml_values=yaml_values)
    except ConfigError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    if ns.show_config:
        print(dump_yaml(cfg), end="")
        parser.exit(0)
    return cfg


# ----------------------------------------------------------------------------------------------------------
# ROS parameters
# ----------------------------------------------------------------------------------------------------------
def from_ros_parameters(
    node: Any, cls: type[T], *, overrides: Mapping[str, Any] | None = None, prefix: str = ""
) -> T:
    """Declare every option of ``cls`` as a ROS parameter of ``node`` and build the config from their values.

    Parameter names are the dotted option names (``worker``, ``ppo.learning_rate``), after ``prefix``
    (``prefix="algo."``: ``algo.nu``); descriptions are the field docstrings; values come from ``--ros-args -p
    name:=value`` or ``--params-file`` (whose nested mappings are the same dotted names). ``None`` defaults are
    declared as the empty string (ROS has no null). ``overrides``: defaults by dotted name. Raises ConfigError
    on an invalid value.
    """
    from rcl_interfaces.msg import ParameterDescriptor

    values: dict[str, Any] = {}
    for opt in options(cls):
        default = (overrides or {}).get(opt.name, _default(opt.field))
        if default is dataclasses.MISSING:
            raise ConfigError(
                f"{cls.__name__}.{opt.name} has no default; pass it as the ROS parameter {prefix}{opt.name}"
            )
        ros_default = _to_ros_value(default)
        descriptor = ParameterDescriptor(description=opt.help, dynamic_typing=True)
        param = node.declare_parameter(prefix + opt.name, ros_default, descriptor)
        _merge(values, opt.path, _from_ros_value(param.value))
    where = (
        f"ROS parameters {prefix}* of node {node.get_name()}"
        if prefix
        else f"ROS parameters of node {node.get_name()}"
    )
    try:
        return from_dict(cls, values, source=where)
    except ConfigError as exc:
        raise (qualify(exc, cls, prefix) if prefix else exc) from None


def to_ros_parameters(obj: Any, *, linked: bool = True) -> dict[str, Any]:
    """The nested mapping of ``obj`` for a ROS parameter file (``ros__parameters:``): None and () as ""."""
    out: dict[str, Any] = {}
    for key, value in to_dict(obj, linked=linked).items():
        out[key] = _ros_tree(value)
    return out


def _ros_tree(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _ros_tree(v) for k, v in value.items()}
    return _to_ros_value(value)


def _to_ros_value(value: Any) -> Any:
    """ROS has no null and no empty typed array: None and () are declared as the empty string."""
    if value is None or (isinstance(value, tuple | list) and not value):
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
