"""What the file kinds share: their field types, their errors, their JSON Schemas.

Scenario, sweep and tune files are each one typed model (`scenario.ScenarioFile`,
`sweep.spec.SweepFile`, `tune.config.TuneFile`) built from the types here: the model
holds the structure (sections, keys, types, defaults, ranges, choices); the loaders
keep the checks that need several fields. pydantic v2 rather than msgspec: it exports
JSON Schema (`json_schemas`, docs/schema/), runs our validators with our messages,
and has discriminated unions (the [plant] table per kind); msgspec parses faster,
which does not matter for a file read once.

An error names the field: `[section] key: message` (`config_error`).
"""

import functools
import importlib
import json
import math
import re
import types
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, Union, get_args, get_origin

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Tag, ValidationError, WithJsonSchema
from pydantic.json_schema import GenerateJsonSchema
from pydantic_core import PydanticCustomError

from .errors import ConfigError

#: numbers larger in magnitude are refused as absurd (they overflow the design computations)
MAX_MAGNITUDE = 1e12
#: integer fields are bounded where jax would overflow (PRNG seeds are 32-bit here)
SEED_LIMIT = 2**32
MAX_STEPS_LIMIT = 2**31
_ANGLE = re.compile(r"^\s*([+-]?)\s*(\d+(?:\.\d*)?|\.\d+)?\s*\*?\s*pi\s*(?:/\s*(\d+(?:\.\d*)?))?\s*$")
_NUMBER = {"type": "number", "minimum": -MAX_MAGNITUDE, "maximum": MAX_MAGNITUDE}


def fail(message: str):
    """Refuse a value with our own message (pydantic keeps it as the error's text)."""
    raise PydanticCustomError("config", "{message}", {"message": message})


def _checked(check, json_schema: dict) -> Any:
    return Annotated[Any, BeforeValidator(check), WithJsonSchema(json_schema)]


def _number(value, *, positive=False, nonnegative=False, integer=False, below=None, hint=""):
    """A finite number of at most MAX_MAGNITUDE in magnitude: an int if `integer`, else a float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        fail(f"expected a number, got {value!r}")
    if not math.isfinite(value):
        fail(f"must be finite, got {value!r}")
    if abs(value) > MAX_MAGNITUDE:
        fail(f"{value!r} is absurdly large (the limit is {MAX_MAGNITUDE:g} in magnitude)")
    if integer and int(value) != value:
        fail(f"expected an integer, got {value!r}")
    if positive and value <= 0:
        fail(f"must be positive, got {value!r}")
    if nonnegative and value < 0:
        fail(f"must be non-negative, got {value!r}")
    if below is not None and value >= below:
        fail(f"must be below {below}{f' ({hint})' if hint else ''}, got {value!r}")
    return int(value) if integer else float(value)


def number(*, positive=False, nonnegative=False, integer=False, below=None, hint="") -> Any:
    """The type of a number field with its range (`hint`: why the bound)."""
    json_schema = {**_NUMBER, "type": "integer" if integer else "number"}
    if positive:
        json_schema.pop("minimum")
        json_schema["exclusiveMinimum"] = 0
    if nonnegative:
        json_schema["minimum"] = 0
    if below is not None:
        json_schema["exclusiveMaximum"] = below
    kw = dict(positive=positive, nonnegative=nonnegative, integer=integer, below=below, hint=hint)
    return _checked(functools.partial(_number, **kw), json_schema)


Positive = number(positive=True)
NonNegative = number(nonnegative=True)
Integer = number(integer=True)
Count = number(positive=True, integer=True)
Seed = number(nonnegative=True, integer=True, below=SEED_LIMIT)
Steps = number(positive=True, integer=True, below=MAX_STEPS_LIMIT)
Fraction = number(nonnegative=True, below=1.0)
RelTol = number(positive=True, below=1.0, hint="a relative tolerance, such as 1e-8")


def _numeric(value) -> bool:
    """Numbers, or nested lists of numbers (no strings or booleans)."""
    if isinstance(value, list | tuple):
        return all(_numeric(v) for v in value)
    if hasattr(value, "dtype"):
        return np.asarray(value).dtype.kind in "fiu"
    return isinstance(value, int | float) and not isinstance(value, bool)


def _angles(value):
    """`value` with its strings read as angles (`_angle`), at any depth of nesting."""
    if isinstance(value, str):
        return _angle(value)
    return [_angles(v) for v in value] if isinstance(value, list) else value


def _array(value, shape: str, positive=False, angles=False) -> np.ndarray:
    """A finite float array; `shape` names its sizes for the message (the loader checks them).
    With `angles`, entries may be strings such as "pi/4" (`Angle`)."""
    if angles:
        value = _angles(value)
    if not _numeric(value):
        fail(f"expected a numeric array of shape {shape}, got {value!r}")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):  # ragged nested lists
        fail(f"expected a numeric array of shape {shape}, got a ragged {value!r}")
    if not np.all(np.isfinite(arr)):
        fail("must be finite (found NaN or inf)")
    if np.any(np.abs(arr) > MAX_MAGNITUDE):
        fail(f"has absurdly large entries (the limit is {MAX_MAGNITUDE:g} in magnitude)")
    if positive and np.any(arr <= 0):
        fail(f"must be positive, got {arr.tolist()}")
    return arr


def array(*sizes: str, positive=False, angles=False) -> Any:
    """The type of an array field (np.ndarray) of rank len(sizes), e.g. array("n", "m"); the
    sizes (the observer's n and m) are known only once the file's [observer] is read.
    `angles`: its entries may also be written as "pi/4" and the like."""
    shape = f"({', '.join(sizes)}{',' if len(sizes) == 1 else ''})"
    json_schema = {"type": "number", "exclusiveMinimum": 0, "maximum": MAX_MAGNITUDE} if positive else _NUMBER
    if angles:
        json_schema = {"anyOf": [json_schema, {"type": "string", "pattern": _ANGLE.pattern}]}
    for _ in sizes:
        json_schema = {"type": "array", "items": json_schema}
    return _checked(functools.partial(_array, shape=shape, positive=positive, angles=angles), json_schema)


def choice(*options) -> Any:
    """One of `options` (a literal: an enum in JSON Schema)."""

    def check(value):
        if value not in options:
            fail(f"must be one of {list(options)}, got {value!r}")
        return value

    return Annotated[Literal[options], BeforeValidator(check)]


def _angle(value) -> float:
    """A number, or a string such as "pi/2", "-pi/3", "2*pi/3", "0.25 pi"."""
    if not isinstance(value, str):
        return _number(value)
    m = _ANGLE.match(value)
    if not m:
        fail(f'cannot read {value!r} as an angle (a number or e.g. "-pi/3")')
    sign, factor, denom = m.groups()
    if denom is not None and float(denom) == 0:
        fail(f"division by zero in {value!r}")
    x = (float(factor) if factor else 1.0) * math.pi / (float(denom) if denom else 1.0)
    return _number(-x if sign == "-" else x)


Angle = _checked(_angle, {"anyOf": [_NUMBER, {"type": "string", "pattern": _ANGLE.pattern}]})


def _flag(value) -> bool:
    if not isinstance(value, bool):
        fail(f"expected true or false, got {value!r}")
    return value


Flag = _checked(_flag, {"type": "boolean"})


def text(what: str = "a string") -> Any:
    def check(value):
        if not isinstance(value, str):
            fail(f"expected {what}, got {value!r}")
        return value

    return _checked(check, {"type": "string"})


Text = text()
FilePath = text("a path")


def names(*options, distinct=True) -> Any:
    """A non-empty list out of `options` (`distinct`: without repeats)."""

    def check(value):
        if (
            not isinstance(value, list)
            or not value
            or any(x not in options for x in value)
            or (distinct and len(set(value)) != len(value))
        ):
            fail(f"expected {'distinct names' if distinct else 'names'} from {list(options)}, got {value!r}")
        return value

    item = {"enum": list(options), "type": "string"}
    return _checked(
        check, {"type": "array", "items": item, "minItems": 1, **({"uniqueItems": True} if distinct else {})}
    )


def tagged(pick, members: dict, **discriminator) -> Any:
    """A discriminated union: `pick(value)` names the member of `members` that validates the
    value (errors and JSON Schema are that member's); `discriminator`: Discriminator's options."""
    union = Union[tuple(Annotated[t, Tag(k)] for k, t in members.items())]  # noqa: UP007
    return Annotated[union, Discriminator(pick, **discriminator)]


class Table(BaseModel):
    """A TOML table: its keys are the fields, any other key is an error."""

    model_config = ConfigDict(extra="forbid")

    @classmethod
    def unknown_key(cls, key: str) -> str:
        return f"unknown key (known: {', '.join(_fields(cls))})"

    @classmethod
    def note(cls, key: str) -> str:
        """What follows the name of the table at `key` in a message (e.g. what it is merged with)."""
        return ""

    @classmethod
    def required_key(cls, key: str) -> str:
        description = cls.model_fields[_names(cls)[key]].description
        return f"required ({description})" if description else "required"


class File(Table):
    """A TOML document (or a table of documents' sections): its fields are sections.

    A document kind (`DOCUMENTS`) names the `command` that runs it; a file of another
    kind given to it is refused as such, not by its first missing or unknown key."""

    command: ClassVar[str | None] = None

    @classmethod
    def other_kind(cls, raw) -> str | None:
        """What to say of `raw` when its sections are all another document kind's, else None."""
        if not (cls.command and isinstance(raw, dict) and raw) or set(raw) & set(_fields(cls)):
            return None
        for kind, where in DOCUMENTS.items():
            module, name = where.split(":")
            other = getattr(importlib.import_module(module), name)
            if other is not cls and set(raw) <= set(_fields(other)):
                sections = ", ".join(f"[{s}]" for s in raw)
                return f"this is a {kind} file ({sections}): run it with `jaxadapt {other.command}`"
        return None


#: the document kinds, each run by its model's `command` (imported only to name a file's kind)
DOCUMENTS = {
    "scenario": "jaxadapt.scenario:ScenarioFile",
    "sweep": "jaxadapt.sweep.spec:SweepFile",
    "tune": "jaxadapt.tune.config:TuneFile",
}


# ---------------------------------------------------------------- pydantic's errors in our words


def parse(model: type[Table], raw, kind: type[ConfigError]):
    """`raw` validated by `model`, or a `kind` error naming the field."""
    try:
        return model.model_validate(raw)
    except ValidationError as e:
        other = model.other_kind(raw) if _is(model, File) else None
        raise (kind(other) if other else config_error(e, model, kind)) from None


def config_error(error: ValidationError, model: type[Table], kind: type[ConfigError]) -> ConfigError:
    """The first error of `model`'s validation as a `kind`, in the form `[section] key: message`
    (documents inside a table, like a sweep's [cases.NAME.scenario], prefix their own)."""
    e = error.errors(include_url=False)[0]
    return kind(_explain(model, tuple(e["loc"]), e))


def _names(model) -> dict[str, str]:
    """key in the file -> field name"""
    return {f.alias or name: name for name, f in model.model_fields.items()}


def _fields(model) -> dict[str, Any]:
    """key in the file -> annotation"""
    return {key: model.model_fields[name].annotation for key, name in _names(model).items()}


def _tag(annotation):
    if get_origin(annotation) is Annotated:
        return next((m.tag for m in get_args(annotation)[1:] if isinstance(m, Tag)), None)


def _resolve(node, loc: tuple):
    """`node` without Annotated and Optional, and a union's member named by the tag in `loc`."""
    while True:
        if get_origin(node) is Annotated:
            node = get_args(node)[0]
        elif get_origin(node) in (Union, types.UnionType):
            members = [a for a in get_args(node) if a is not type(None)]
            tags = {_tag(m): m for m in members}
            if loc and loc[0] in tags:
                node, loc = tags[loc[0]], loc[1:]
            elif len(members) == 1:
                node = members[0]
            else:
                return node, loc
        else:
            return node, loc


def _is(node, base) -> bool:
    return isinstance(node, type) and issubclass(node, base)


def _is_table(node) -> bool:
    return _is(node, Table) or get_origin(node) is dict


def _indices(node, loc: tuple) -> str:
    """`[i][j]` for the list positions in `loc` (a value's)."""
    out = ""
    node, loc = _resolve(node, loc)
    while loc and isinstance(loc[0], int) and get_origin(node) is list:
        out += f"[{loc[0]}]"
        node, loc = _resolve(get_args(node)[0], loc[1:])
    return out


_BUILTIN = {
    "model_type": "expected a table",
    "dict_type": "expected a table",
    "list_type": "expected a list, got {input!r}",
    "string_type": "expected a string, got {input!r}",
}


def _message(e) -> str:
    if e["type"] == "config":
        return e["msg"]
    return _BUILTIN.get(e["type"], "{msg} (got {input!r})").format(msg=e["msg"], input=e.get("input"))


def _explain(node, loc: tuple, e, outer: str = "", path: tuple = (), note: str = "") -> str:
    node, loc = _resolve(node, loc)
    here = " ".join(filter(None, (outer, f"[{'.'.join(map(str, path))}]" if path else "")))
    inner = here + note  # where the keys of this table are named
    if _is(node, File):
        if not loc:
            return f"{here}: {_message(e)}" if here else _message(e)
        section, fields = loc[0], _fields(node)
        if section not in fields:
            return f"{here + ': ' if here else ''}unknown section [{section}] (known: {', '.join(fields)})"
        return _explain(fields[section], loc[1:], e, inner, (section,))
    if _is_table(node):
        if not loc:
            if e["type"] == "missing":  # a required section: name its first required key
                key = next(k for k, n in _names(node).items() if node.model_fields[n].is_required())
                return f"{inner} {key}: {node.required_key(key)}"
            return f"{here}: {_message(e)}"
        key, rest = loc[0], loc[1:]
        if get_origin(node) is dict:
            return _explain(get_args(node)[1], rest, e, outer, (*path, key))
        fields = _fields(node)
        if key not in fields:
            return f"{inner} {key}: {node.unknown_key(key)}"
        if _is_table(_resolve(fields[key], rest)[0]):
            return _explain(fields[key], rest, e, outer, (*path, key), node.note(key))
        message = node.required_key(key) if e["type"] == "missing" else _message(e)
        return f"{inner} {key}{_indices(fields[key], rest)}: {message}"
    field = e.get("ctx", {}).get("field")  # a discriminated union's refused tag (its table's key `field`)
    if field and isinstance(e.get("input"), dict):
        return f"{inner} {field}: {_message(e)}, got {e['input'].get(field)!r}"
    return f"{here}: {_message(e)}"


# ---------------------------------------------------------------- JSON Schema


class _Export(GenerateJsonSchema):
    """JSON Schema without generated titles of fields, nor null (TOML has none: a key left out
    takes its default or is derived)."""

    def field_title_should_be_set(self, schema) -> bool:
        return False

    def nullable_schema(self, schema):
        return self.generate_inner(schema["schema"])

    def default_schema(self, schema):
        json_schema = super().default_schema(schema)
        if json_schema.get("default", 0) is None:
            del json_schema["default"]
        return json_schema


def json_schemas() -> dict[str, dict]:
    """The JSON Schema of each file kind (draft 2020-12), for editors that validate TOML."""
    from .scenario import ScenarioFile
    from .sweep.spec import SweepFile
    from .tune.config import TuneFile

    models = {"scenario": ScenarioFile, "sweep": SweepFile, "tune": TuneFile}
    return {
        kind: {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            **model.model_json_schema(schema_generator=_Export),
        }
        for kind, model in models.items()
    }


def write_json_schemas(folder) -> None:
    """FOLDER/{scenario,sweep,tune}.schema.json; docs/schema/ holds them (tests/test_schema.py
    checks that they are current)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for kind, json_schema in json_schemas().items():
        (folder / f"{kind}.schema.json").write_text(json.dumps(json_schema, indent=2) + "\n")
