"""Declarative configs: every stage's config is a dataclass whose fields carry their constraints, checked by pydantic
wherever the config is built or a field is set, and nowhere else.

A config class is declared with :func:`settings` (a pydantic dataclass: ``dataclasses.fields``, ``asdict``,
``replace``, pickling and the field metadata of :func:`~schedcp_cli.config.signed_since` work as for any dataclass)
and annotated with the types below (``Annotated[Int, Field(ge=1)]``: an integer >= 1). A bad value is one
:class:`ConfigValueError` naming the key, the value and the bound (``--seeds = 0: must be >= 1``,
``run.toml [train].ddqn.lr = -0.001: must be > 0``). Rules that span fields and that the types cannot say are the
classes' ``model_validator``s; each one is listed in ``docs/configuration.md``.

:func:`build` turns a table of plain values (a TOML table, a stored ``config.json``) into a config, :func:`overlay`
sets a table's keys on a config (a preset) and changes nothing else, :func:`assign` sets one option; each names
where its values came from.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import typing
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import pydantic.dataclasses
from pydantic import (
    AfterValidator,
    AllowInfNan,
    ConfigDict,
    Field,
    Strict,
    StrictBool,
    StrictInt,
    StrictStr,
    TypeAdapter,
    ValidationError,
)

from .errors import SchedcpError

T = TypeVar("T")

MODEL = ConfigDict(extra="forbid", validate_assignment=True, revalidate_instances="never")

# --------------------------------------------------------------------------------------------------------------------
# The value types (strict: "3" is not 3, true is not 1, 2.0 is not an integer; an int stays an int where a number is
# asked for, so that a config, and its hash, is what was written)
# --------------------------------------------------------------------------------------------------------------------
Int = StrictInt
Bool = StrictBool
Str = StrictStr
Real = Annotated[StrictInt | Annotated[float, Strict(), AllowInfNan(False)], Field(union_mode="left_to_right")]
NonNegative = Annotated[Real, Field(ge=0)]
Positive = Annotated[Real, Field(gt=0)]
Fraction = Annotated[Real, Field(ge=0, le=1)]

NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.,=+-]{0,199}")
NAME_HINT = ("one path component: letters, digits and _ . , = + - (starting with a letter or digit, no '..'), at most "
             "200 characters")


def _path_component(value: str) -> str:
    if not NAME_RE.fullmatch(value) or ".." in value:
        raise ValueError("not a valid name")
    return value


Name = Annotated[StrictStr, AfterValidator(_path_component)]  # one path component under the cache


def one_of(choices: Callable[[], typing.Iterable[str]] | typing.Iterable[str], what: str = "") -> Any:
    """A string among ``choices`` (a collection, or a function giving one where the choices can grow, as reward
    kinds do): ``Annotated[Str, one_of(...)]``."""
    def check(value: str) -> str:
        known = list(choices() if callable(choices) else choices)
        if value not in known:
            raise ValueError(f"expected {' or '.join(known) if len(known) <= 2 else 'one of ' + ', '.join(known)}"
                             + (f" ({what})" if what else ""))
        return value

    return AfterValidator(check)


# --------------------------------------------------------------------------------------------------------------------
# Config classes
# --------------------------------------------------------------------------------------------------------------------
class ConfigValueError(SchedcpError):
    """A config value out of its type or bounds: ``<where><key> = <value>: <problem>`` on one line. ``key`` (dotted,
    ``ddqn.hidden[0]``), ``value`` and ``problem`` are kept, so that a command can name the option it came from."""

    def __init__(self, where: str, key: str, value: Any, problem: str, *, hint: str | None = None,
                 shown: bool = True):
        self.where, self.key, self.value, self.problem, self.shown = where, key, value, problem, shown
        super().__init__(_message(where, key, value, problem, shown), hint=hint)

    def named(self, where: str, key: str | None = None) -> ConfigValueError:
        """The same error, said of ``where`` (an option, a file's table) and ``key`` (default: its own)."""
        return ConfigValueError(where, self.key if key is None else key, self.value, self.problem, hint=self.hint,
                                shown=self.shown)


def _compose(where: str, key: str) -> str:
    """``where`` and ``key`` as one name: ``EvalConfig.`` + ``seeds``, ``run.toml [train]`` + ``ddqn.lr`` (joined by a
    dot), ``--bandwidth`` + ``[2]``."""
    if not key or not where:
        return key or where
    return where + key if where.endswith(".") or key.startswith("[") else f"{where}.{key}"


def _message(where: str, key: str, value: Any, problem: str, shown: bool) -> str:
    name = _compose(where, key).rstrip(".")
    return f"{name} = {_show(value)}: {problem}" if shown else f"{name}: {problem}"


def _show(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                for v in value):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    return repr(value)


@typing.dataclass_transform(field_specifiers=(dataclasses.field, Field))
def settings(cls: type[T]) -> type[T]:
    """A config class: ``cls`` as a pydantic dataclass that checks its fields' annotations (types and bounds) and its
    ``model_validator``s whenever it is built or a field is set; a bad value is a :class:`ConfigValueError` naming
    the class and the field (``EvalConfig.seeds = 0: must be >= 1``)."""
    out = pydantic.dataclasses.dataclass(cls, config=MODEL)
    init, setattr_ = out.__init__, out.__setattr__

    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        try:
            init(self, *args, **kwargs)
        except ValidationError as exc:
            raise config_error(exc, out, f"{out.__name__}.") from None

    @functools.wraps(setattr_)
    def __setattr__(self: Any, name: str, value: Any) -> None:
        try:
            setattr_(self, name, value)
        except ValidationError as exc:
            raise config_error(exc, out, f"{out.__name__}.") from None

    out.__init__ = __init__  # type: ignore[method-assign]
    out.__setattr__ = __setattr__  # type: ignore[method-assign]
    return typing.cast("type[T]", out)


@functools.cache
def _adapter(cls: type) -> TypeAdapter:
    return TypeAdapter(cls)


def build(cls: type[T], data: Any, where: str = "") -> T:
    """``cls`` from a (nested) table of plain values, every key and value checked: an unknown key or a bad value is a
    one-line error naming ``where`` and the key."""
    if not isinstance(data, dict):
        raise SchedcpError(f"{where or cls.__name__}: expected a table, got {type(data).__name__}")
    try:
        return typing.cast(T, _adapter(typing.cast(Any, cls)).validate_python(data))
    except ValidationError as exc:
        raise config_error(exc, cls, where) from None


def overlay(obj: T, table: Any, where: str) -> T:
    """``obj`` (a config, e.g. a preset's) with the keys of ``table`` in place of its values, nested tables onto
    nested configs, built and checked as one new config: a TOML table changes only what it names, and a rule across
    fields sees the table's keys together, whatever their order (``fov_down_deg`` and ``fov_up_deg`` set at once)."""
    if not isinstance(table, dict):
        raise SchedcpError(f"{where}: expected a table, got {type(table).__name__}")
    return build(type(obj), _merged(obj, table), where)


def _merged(obj: Any, table: dict[str, Any]) -> dict[str, Any]:
    """The fields of ``obj`` (nested configs as they are, already checked) with ``table``'s keys in their place; a
    nested table merged into its nested config the same way. An unknown key is passed on for :func:`build` to name."""
    out: dict[str, Any] = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    for key, value in table.items():
        current = out.get(key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            out[key] = _merged(current, value)
        else:
            out[key] = value
    return out


def with_values(obj: T, values: dict[str, tuple[str, Any]]) -> T:
    """A new ``obj`` with several fields set at once, ``{field: (option, value)}``, built and checked as one config, so
    that a rule across fields sees them together whatever their order; a bad value is a one-line error naming its
    option (``--episodes = 0: must be >= 100``), a broken rule across fields names the options given."""
    try:
        return build(type(obj), _merged(obj, {key: value for key, (_, value) in values.items()}), "")
    except ConfigValueError as exc:
        head = re.split(r"[.\[]", exc.key, maxsplit=1)[0]
        if head in values:
            raise exc.named(values[head][0], exc.key[len(head):].lstrip(".")) from None
        raise exc.named(", ".join(option for option, _ in values.values())) from None


def assign(obj: Any, key: str, value: Any, option: str) -> None:
    """``obj.key = value``, checked; a bad value is a one-line error naming ``option`` (``--episodes``, or
    ``run.toml [train].episodes``) and the bound."""
    try:
        setattr(obj, key, value)
    except ConfigValueError as exc:
        rest = exc.key[len(key):].lstrip(".") if exc.key.startswith(key) else exc.key
        raise exc.named(option, rest) from None


# --------------------------------------------------------------------------------------------------------------------
# pydantic's errors as the toolkit's one-line errors
# --------------------------------------------------------------------------------------------------------------------
_MEMBER_TAGS = re.compile(r"^(int|float|str|bool|none|list|tuple|dict|constrained-\w+|function-\w+\[.*\]|"
                          r"tagged-union\[.*\]|lax-or-strict\[.*\]|json-or-python\[.*\]|nullable\[.*\])$")
_TYPE_WORDS = {"int_type": "expected an integer", "int_from_float": "expected an integer",
               "int_parsing": "expected an integer", "float_type": "expected a number",
               "float_parsing": "expected a number", "bool_type": "expected true or false",
               "bool_parsing": "expected true or false", "string_type": "expected a string",
               "list_type": "expected a list", "tuple_type": "expected a list", "dict_type": "expected a table",
               "dataclass_type": "expected a table", "dataclass_exact_type": "expected a table",
               "none_required": "expected nothing"}


def _field_path(loc: tuple) -> tuple:
    """``loc`` without pydantic's union-member tags (``('lr', 'float')`` -> ``('lr',)``)."""
    return tuple(p for p in loc if not (isinstance(p, str) and _MEMBER_TAGS.match(p)))


def _key(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _number(x: Any) -> str:
    return _show(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else str(x)


def _problem(err: Any) -> tuple[str, bool]:
    """What is wrong, and whether the value is worth showing."""
    kind, ctx = err["type"], err.get("ctx") or {}
    bounds = {"greater_than_equal": (">=", "ge"), "greater_than": (">", "gt"), "less_than_equal": ("<=", "le"),
              "less_than": ("<", "lt")}
    if kind in bounds:
        op, k = bounds[kind]
        return f"must be {op} {_number(ctx[k])}", True
    if kind == "finite_number":
        return "must be a finite number", True
    if kind in ("value_error", "assertion_error"):
        return str(ctx.get("error") or err["msg"]).removeprefix("Value error, "), True
    if kind in ("too_long", "too_short"):
        lo, hi = ctx.get("min_length"), ctx.get("max_length")
        n = ctx.get("actual_length")
        if kind == "too_short":
            return f"expected at least {lo} value(s), got {n}", True
        return f"expected at most {hi} value(s), got {n}", True
    if kind == "literal_error":
        return f"expected {ctx.get('expected')}", True
    if kind in _TYPE_WORDS:
        return f"{_TYPE_WORDS[kind]}, got {type(err['input']).__name__}", True
    return str(err["msg"]), True


def config_error(exc: ValidationError, cls: type, where: str) -> SchedcpError:
    """The first of ``exc``'s errors as a one-line :class:`ConfigValueError` (an unknown key: a
    :class:`~schedcp_cli.errors.SchedcpError` listing the known ones); where one value failed every member of a
    union (an integer or a float), the most telling member's error."""
    errors = exc.errors(include_url=False)
    first = _field_path(errors[0]["loc"])
    same = [e for e in errors if _field_path(e["loc"]) == first]
    err = next((e for e in same if e["type"] not in _TYPE_WORDS), same[0])
    if len(same) > 1 and err["type"] in _TYPE_WORDS:
        err = {**err, "type": "float_type"}  # "3" for a number: neither member's word, the union's
    path = first
    if err["type"] == "unexpected_keyword_argument":
        owner = _class_at(cls, path[:-1])
        known = ", ".join(sorted(f.name for f in dataclasses.fields(owner))) if owner else ""
        return SchedcpError(f"{_compose(where, _key(path[:-1])).rstrip('.') or cls.__name__}: unknown key "
                            f"'{path[-1]}'", hint=f"known: {known}" if known else None)
    problem, shown = _problem(err)
    if not first and err["type"] in ("value_error", "assertion_error"):  # a rule across fields: its own words
        return ConfigValueError(where.rstrip("."), "", None, problem, shown=False)
    value = err.get("input")
    return ConfigValueError(where, _key(path), value, problem, shown=shown and not isinstance(value, dict),
                            hint=NAME_HINT if problem == "not a valid name" else None)


def _class_at(cls: type, path: tuple) -> type | None:
    """The config class reached from ``cls`` through the nested config fields ``path``."""
    for part in path:
        if not isinstance(part, str) or not dataclasses.is_dataclass(cls):
            return None
        hints = typing.get_type_hints(cls)
        tp = hints.get(part)
        cls = next((a for a in (tp, *typing.get_args(tp)) if isinstance(a, type) and dataclasses.is_dataclass(a)),
                   None)  # type: ignore[assignment]
        if cls is None:
            return None
    return cls if dataclasses.is_dataclass(cls) else None
