"""Click options generated from a stage's config dataclass, so every setting is declared once:
the field's name gives the option (``--field-name``), its type the parser, its docstring the help;
a nested config's fields get options of their own names. Options default to None ("not given"):
the recipe supplies the value, an explicit option overrides it."""
from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
import types
import typing
from collections.abc import Mapping

import click

from stages.generate import parse_shard  # i/n of --shard; an ArtifactError is the command's one-line error


_CONVERTERS: dict[tuple[type, str], typing.Callable] = {}
"""(config class, field) -> parser of its command-line text, for fields click cannot type."""


@functools.lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """{field name: its attribute docstring} of a dataclass, read from its source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(nxt, ast.Expr) \
                and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _click_type(hint) -> tuple[typing.Any, typing.Callable | None]:
    """(click type, converter of the parsed value) for a field's type hint."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or origin is types.UnionType:
        inner = [a for a in args if a is not type(None)]
        return _click_type(inner[0]) if len(inner) == 1 else (str, None)
    if hint is bool:
        return bool, None
    if hint in (int, float, str):
        return hint, None
    if origin is tuple and args == (int, int):
        return str, parse_shard
    if origin is tuple:
        return str, lambda text: tuple(t for t in text.split(",") if t)
    raise TypeError(f"no command-line type for {hint!r}")


def option_fields(cls, path: tuple[str, ...] = ()) -> list[tuple[type, dataclasses.Field, tuple[str, ...]]]:
    """``(owning class, field, path of nested config fields to it)`` of every field of ``cls`` that
    gets an option: its own, and a nested config's fields under their own names (the option of
    ``KeyframeStageConfig.heuristic.velocity_threshold`` is ``--velocity-threshold``)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out.extend(option_fields(hints[f.name], path + (f.name,)))
        else:
            out.append((cls, f, path))
    names = [f.name for _, f, _ in out]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise TypeError(f"{cls.__name__}: options {twice} declared twice (a nested config repeats a field name)")
    return out


def config_options(cls, from_recipe: bool = True):
    """Decorator adding one option per field of ``cls`` and of its nested configs. Their help ends
    in ``[default: from the recipe]``, or with ``from_recipe=False`` (a command without a recipe)
    in the field's default."""

    def deco(fn):
        for owner, f, _ in reversed(option_fields(cls)):
            ctype, convert = _click_type(typing.get_type_hints(owner)[f.name])
            name = f.name.replace("_", "-")
            default = "from the recipe" if from_recipe else \
                (f.default if f.default is not dataclasses.MISSING else f.default_factory())
            help_text = field_docs(owner).get(f.name, "").replace("``", "").split(". ")[0].rstrip(".") + \
                f". [default: {default}]"
            if convert is not None:
                _CONVERTERS[(owner, f.name)] = convert
            if ctype is bool:
                off = f"--{name[3:]}" if name.startswith("no-") else f"--no-{name}"
                fn = click.option(f"--{name}/{off}", f.name, default=None, help=help_text)(fn)
            else:
                fn = click.option(f"--{name}", f.name, type=ctype, default=None, help=help_text)(fn)
        return fn
    return deco


def given_options(cls, kwargs: dict) -> dict:
    """Remove the options of ``cls``'s fields from ``kwargs``; return those given on the command
    line, parsed (a parse error is an ArtifactError, for the command's one-line error), a nested
    config's under its field: ``{"heuristic": {"velocity_threshold": 0.2}}``."""
    given: dict = {}
    for owner, f, path in option_fields(cls):
        value = kwargs.pop(f.name, None)
        if value is not None:
            convert = _CONVERTERS.get((owner, f.name))
            where = given
            for part in path:
                where = where.setdefault(part, {})
            where[f.name] = value if convert is None else convert(value)
    return given


def apply_options(config, given: dict):
    """``config`` with the options ``given`` (:func:`given_options`) replacing its fields; a nested
    config keeps the fields that were not given."""
    changes = {}
    for name, value in given.items():
        current = getattr(config, name)
        if isinstance(value, dict) and dataclasses.is_dataclass(current):
            value = apply_options(current, value)
        elif isinstance(value, dict) and isinstance(current, Mapping):  # a recipe's nested section, unparsed
            value = {**current, **value}
        changes[name] = value
    return dataclasses.replace(config, **changes) if changes else config
