"""Leaf types, the strict base model and the one-line error format of every schema.

Each leaf type validates one value and describes itself (type, range, unit) for the generated
documentation, so that a key's type, range, default and unit are written once, where the key is
declared. The leaf types are stricter than pydantic's own: ``true`` is not a number, ``2.5`` is
not an integer, ``"1e6"`` is not a number, ``.inf``/``.nan`` are refused, and integers that
overflow a float are an error rather than an ``OverflowError``.

:func:`parse` validates a document and raises :class:`~tet_adaptive_ros.errors.InputError` with a
single line naming the path of the first problem, e.g.
``simulation.handles[0].radius: must be a number > 0 (m), got -0.01``.
"""

import math
import numbers
import re
from typing import ClassVar

import numpy as np

from ..errors import InputError, exc_text
from ._compat import ErrorWrapper, pd

#: longest rendering of an offending value in a message
SHOW_CHARS = 60


def show(value):
    """Return a one-line, shortened ``repr`` of a value for an error message."""
    if isinstance(value, np.generic):
        value = value.item()
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a repr that fails must not hide the real error
        text = f"<{type(value).__name__}>"
    text = " ".join(text.split())
    return text if len(text) <= SHOW_CHARS else text[:SHOW_CHARS - 3] + "..."


def fmt_number(x):
    """Compact text of a bound: ``0``, ``0.5``, ``1e-06``, ``1e12``."""
    if isinstance(x, int) or (float(x).is_integer() and abs(x) < 1e6):
        return str(int(x))
    return re.sub(r"e([+-])0*(\d)", lambda m: "e" + ("-" if m.group(1) == "-" else "") + m.group(2), f"{x:.6g}")


class _Anchor(pd.BaseModel):
    """Stands in as the model of errors raised below a field (pydantic needs one)."""


def fail_at(loc, message, exc_type=ValueError):
    """Raise a validation error located ``loc`` (a tuple of keys/indices) below the current field."""
    raise pd.ValidationError([ErrorWrapper(exc_type(message), loc=tuple(loc))], _Anchor)


class U:
    """Unit names (SI) for the leaf types' ``unit`` (names, so declarations hold no string literals)."""

    m = "m"
    s = "s"
    N = "N"
    Hz = "Hz"
    Pa = "Pa"
    per_s = "1/s"
    m_per_s2 = "m/s^2"
    kg_per_m3 = "kg/m^3"
    frames = "frames"


# ----------------------------------------------------------------------------- leaf types

class Leaf:
    """Base of the leaf types: ``validate(value)`` returns the clean value or raises."""

    unit = ""

    @classmethod
    def __get_validators__(cls):
        yield cls.validate

    @classmethod
    def validate(cls, value):  # pragma: no cover - every leaf overrides it
        raise NotImplementedError

    @classmethod
    def type_text(cls):
        """Say what the value is, for the docs ("number", "integer", "a | b")."""
        return "value"

    @classmethod
    def range_text(cls):
        """Give the allowed range for the docs ("", "> 0", "in [0, 1]")."""
        return ""

    @classmethod
    def _unit_suffix(cls):
        return f" ({cls.unit})" if cls.unit else ""


def _interval(gt, ge, lt, le):
    lo = ("(", gt) if gt is not None else ("[", ge) if ge is not None else None
    hi = (")", lt) if lt is not None else ("]", le) if le is not None else None
    if lo and hi:
        return f"in {lo[0]}{fmt_number(lo[1])}, {fmt_number(hi[1])}{hi[0]}"
    if lo:
        return f"{'>' if lo[0] == '(' else '>='} {fmt_number(lo[1])}"
    if hi:
        return f"{'<' if hi[0] == ')' else '<='} {fmt_number(hi[1])}"
    return ""


def _outside(x, gt, ge, lt, le):
    return ((gt is not None and not x > gt) or (ge is not None and not x >= ge)
            or (lt is not None and not x < lt) or (le is not None and not x <= le))


class Real(Leaf):
    """A finite real number (YAML int or float; not a bool, not text) within optional bounds."""

    gt = ge = lt = le = None

    @classmethod
    def type_text(cls):
        return "number"

    @classmethod
    def range_text(cls):
        return _interval(cls.gt, cls.ge, cls.lt, cls.le)

    @classmethod
    def _what(cls):
        rng = cls.range_text()
        return "a number" + (f" {rng}" if rng else "") + cls._unit_suffix()

    @classmethod
    def validate(cls, value):
        if not is_number(value):
            raise TypeError(f"must be {cls._what()}, got {show(value)}")
        try:
            x = float(value)
        except (OverflowError, ValueError):
            raise ValueError(f"must be {cls._what()}, got {show(value)} (too large)") from None
        if not math.isfinite(x) or _outside(x, cls.gt, cls.ge, cls.lt, cls.le):
            raise ValueError(f"must be {cls._what()}, got {show(value)}")
        return x


def is_number(value):
    """Return True for a YAML int or float: not a bool (YAML ``true`` is a bool), not text."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def real(*, gt=None, ge=None, lt=None, le=None, unit=""):
    """Make a :class:`Real` type with these bounds and unit (SI)."""
    return type("Real", (Real,), dict(gt=gt, ge=ge, lt=lt, le=le, unit=unit))


class Count(Leaf):
    """An integer (YAML int, or a float with an integral value) within bounds."""

    ge = le = None

    @classmethod
    def type_text(cls):
        return "integer"

    @classmethod
    def range_text(cls):
        return _interval(None, cls.ge, None, cls.le)

    @classmethod
    def _what(cls):
        rng = cls.range_text()
        return "an integer" + (f" {rng}" if rng else "") + cls._unit_suffix()

    @classmethod
    def validate(cls, value):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise TypeError(f"must be {cls._what()}, got {show(value)}")
        if isinstance(value, numbers.Integral):
            n = int(value)
        else:
            x = float(value)
            if not (math.isfinite(x) and x.is_integer()):
                raise ValueError(f"must be {cls._what()}, got {show(value)}")
            n = int(x)
        if _outside(n, None, cls.ge, None, cls.le):
            raise ValueError(f"must be {cls._what()}, got {show(value)}")
        return n


def count(*, ge=None, le=None, unit=""):
    """Make a :class:`Count` type with these bounds."""
    return type("Count", (Count,), dict(ge=ge, le=le, unit=unit))


class PowerOfTwo(Count):
    """An integer power of two (1, 2, 4, ...)."""

    @classmethod
    def range_text(cls):
        return "a power of 2 " + _interval(None, cls.ge, None, cls.le)

    @classmethod
    def _what(cls):
        return "an integer power of 2 " + _interval(None, cls.ge, None, cls.le)

    @classmethod
    def validate(cls, value):
        n = super().validate(value)
        if n < 1 or n & (n - 1):
            raise ValueError(f"must be {cls._what()}, got {show(value)}")
        return n


def power_of_two(*, ge=1, le=None):
    """Make a :class:`PowerOfTwo` type with these bounds."""
    return type("PowerOfTwo", (PowerOfTwo,), dict(ge=ge, le=le))


class Choice(Leaf):
    """One of a fixed set of words."""

    values = ()

    @classmethod
    def type_text(cls):
        return " | ".join(cls.values)

    @classmethod
    def validate(cls, value):
        if not isinstance(value, str) or value not in cls.values:
            raise ValueError(f"must be one of {', '.join(cls.values)}, got {show(value)}")
        return value


def choice(*values):
    """Make a :class:`Choice` of these words."""
    return type("Choice", (Choice,), dict(values=tuple(values)))


class Flag(Leaf):
    """``true`` or ``false`` (not 0/1, not "yes")."""

    @classmethod
    def type_text(cls):
        return "true | false"

    @classmethod
    def validate(cls, value):
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"must be true or false, got {show(value)}")
        return bool(value)


class Text(Leaf):
    """A string of bounded length."""

    min_len = 0
    max_len = 256

    @classmethod
    def type_text(cls):
        return "text"

    @classmethod
    def range_text(cls):
        return f"{cls.min_len}..{cls.max_len} characters" if cls.min_len else f"<= {cls.max_len} characters"

    @classmethod
    def validate(cls, value):
        if not isinstance(value, str):
            raise TypeError(f"must be text, got {show(value)}")
        if not cls.min_len <= len(value) <= cls.max_len:
            raise ValueError(f"must be text of {cls.range_text()}, got {len(value)}: {show(value)}")
        return value


def text(*, min_len=0, max_len=256):
    """Make a :class:`Text` type with these length bounds."""
    return type("Text", (Text,), dict(min_len=min_len, max_len=max_len))


class Seq(Leaf):
    """A list (YAML sequence; a tuple or 1-D array from code) of items of one type."""

    item = Real
    length = None
    min_len = 0
    max_len = 10_000

    @classmethod
    def type_text(cls):
        inner = cls.item.type_text() if hasattr(cls.item, "type_text") else cls.item.__name__
        n = f"{cls.length} " if cls.length is not None else ""
        if issubclass(cls.item, Seq):
            return f"list of {n}({inner})"
        return f"list of {n}{inner}" + ("s" if not inner.endswith("s") and " " not in inner else "")

    @classmethod
    def range_text(cls):
        inner = cls.item.range_text() if hasattr(cls.item, "range_text") else ""
        parts = [] if cls.length is not None else [f"{cls.min_len}..{cls.max_len} items"]
        if inner:
            parts.append(inner if inner.startswith("each ") else f"each {inner}")
        return ", ".join(parts)

    @classmethod
    def _what(cls):
        n = cls.length if cls.length is not None else f"{cls.min_len}..{cls.max_len}"
        return f"a list of {n} {cls.item.type_text() if hasattr(cls.item, 'type_text') else 'item'}s"

    @classmethod
    def validate(cls, value):
        if isinstance(value, np.ndarray) and value.ndim == 1:
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"must be {cls._what()}, got {show(value)}")
        n = len(value)
        if (cls.length is not None and n != cls.length) or not cls.min_len <= n <= cls.max_len:
            raise ValueError(f"must be {cls._what()}, got {n}: {show(value)}")
        out = []
        for i, v in enumerate(value):
            try:
                out.append(cls.item.validate(v))
            except pd.ValidationError as exc:
                raise pd.ValidationError([ErrorWrapper(exc, loc=(i,))], _Anchor) from None
            except (TypeError, ValueError, AssertionError) as exc:
                fail_at((i,), str(exc), type(exc))
        return tuple(out)


def seq(item, *, length=None, min_len=0, max_len=10_000, unit=None):
    """Make a :class:`Seq` of ``item`` (a leaf type or a model)."""
    return type("Seq", (Seq,), dict(item=item, length=length, min_len=min_len, max_len=max_len,
                                    unit=item.unit if unit is None and hasattr(item, "unit") else unit or ""))


def vec3(*, gt=None, ge=None, lt=None, le=None, unit=""):
    """Three numbers ``[x, y, z]`` with these per-component bounds."""
    return seq(real(gt=gt, ge=ge, lt=lt, le=le, unit=unit), length=3)


class Tagged(Leaf):
    """A mapping whose ``key`` (e.g. ``kind``) picks the model that validates the rest."""

    key = "kind"
    choices = {}
    default = None
    accepts_null = False

    @classmethod
    def type_text(cls):
        return "mapping"

    @classmethod
    def validate(cls, value):
        if value is None and cls.default is not None:
            value = {}
        if not isinstance(value, dict):
            raise TypeError(f"must be a mapping (with '{cls.key}': {', '.join(cls.choices)}), got {show(value)}")
        tag = value.get(cls.key, cls.default)
        if tag is None:
            fail_at((cls.key,), f"is required: one of {', '.join(cls.choices)}")
        if not isinstance(tag, str) or tag not in cls.choices:
            fail_at((cls.key,), f"must be one of {', '.join(cls.choices)}, got {show(tag)}")
        return cls.choices[tag].validate(value)


def tagged(key, choices, default=None):
    """Make a :class:`Tagged` dispatch on ``key`` over ``choices`` ({tag: model})."""
    return type("Tagged", (Tagged,), dict(key=key, choices=dict(choices), default=default,
                                          accepts_null=default is not None))


# ----------------------------------------------------------------------------- models

class Strict(pd.BaseModel):
    """Base of every schema model: unknown keys are errors, ``null`` means "the defaults"."""

    class Config:
        extra = pd.Extra.forbid
        allow_mutation = False
        validate_all = False

    @classmethod
    def validate(cls, value):
        """Build a model from a mapping (``None``: all defaults); TypeError for anything else."""
        if isinstance(value, cls):
            return value
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise TypeError(f"must be a mapping, got {show(value)}")
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            fail_at((show(bad[0]),), "unknown key (keys are words)")
        return cls(**value)

    @pd.root_validator(pre=True)
    def _known_keys(cls, values):
        unknown = [k for k in values if k not in cls.__fields__]
        if unknown:
            fail_at((unknown[0],), f"unknown key (known: {', '.join(cls.__fields__)})")
        return values

    #: a YAML null in place of this block means "all defaults"
    accepts_null: ClassVar[bool] = True

    @pd.validator("*", pre=True)
    def _null_block_is_default(cls, value, field):
        # ``damping:`` with nothing after it is YAML null: it means "the defaults", as {} does
        if value is None and not field.allow_none and getattr(field.type_, "accepts_null", False):
            return {}
        return value

    @classmethod
    def type_text(cls):
        return "mapping"


# ----------------------------------------------------------------------------- errors

_BUILTIN_MESSAGES = {
    "field required": "is required",
    "none is not an allowed value": "must be set (got null)",
    "value is not a valid dict": "must be a mapping",
    "value is not a valid list": "must be a list",
    "extra fields not permitted": "unknown key",
}


#: messages (pydantic's own) that gain the offending value
_ADD_VALUE = ("must be a mapping", "must be a list")


def _lookup(data, loc):
    """Find the value at ``loc`` inside ``data`` (a sentinel when the path does not exist)."""
    cur = data
    for part in loc:
        if part == "__root__":
            continue
        if isinstance(cur, dict) and part in cur:
            cur = cur[part]
        elif isinstance(cur, (list, tuple)) and isinstance(part, int) and 0 <= part < len(cur):
            cur = cur[part]
        else:
            return _MISSING
    return cur


_MISSING = object()


def format_path(loc, where=""):
    """Write a location as a path: ``('handles', 0, 'radius')`` -> ``where.handles[0].radius``."""
    out = where or ""
    for part in loc:
        if part == "__root__":
            continue
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(document)"


def one_line(exc, where="", data=_MISSING):
    """Say in one line what a pydantic ValidationError found: the first problem and its path."""
    errors = exc.errors()
    first = errors[0]
    loc = tuple(first["loc"])
    msg = " ".join(str(first["msg"]).split())
    msg = _BUILTIN_MESSAGES.get(msg, msg)
    if msg in _ADD_VALUE and data is not _MISSING:
        value = _lookup(data, loc)
        if value is not _MISSING:
            msg += f", got {show(value)}"
    more = len(errors) - 1
    tail = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
    return f"{format_path(loc, where)}: {msg}{tail}"


def parse(model, data, where="", source=None, error=InputError):
    """Validate ``data`` with ``model`` (a Strict model or leaf type); ``error`` with one line.

    ``where`` prefixes the key path (``simulation`` -> ``simulation.mode``); ``source`` (a file
    name) prefixes the whole message.
    """
    head = f"{source}: " if source else ""
    try:
        return model.validate(data)
    except pd.ValidationError as exc:
        raise error(head + one_line(exc, where, data)) from None
    except (TypeError, ValueError, AssertionError) as exc:
        raise error(f"{head}{where or '(document)'}: {exc_text(exc)}") from None
    except RecursionError:
        raise error(f"{head}{where or '(document)'}: nested too deeply") from None


def check_field(model, name, value, where=""):
    """Validate one field ``name`` of ``model`` on its own; returns the clean value."""
    field = model.__fields__[name]
    clean, error = field.validate(value, {}, loc=name, cls=model)
    if error is not None:
        errors = error if isinstance(error, list) else [error]
        raise InputError(one_line(pd.ValidationError(errors, model), where, {name: value})) from None
    return clean
