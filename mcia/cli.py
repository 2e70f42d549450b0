"""Command lines generated from frozen config dataclasses, one flag per setting.

Every entry point's config nests the library's configs (``MainConfig(ppo=PPOConfig(), env=...)``)
rather than re-declaring their fields; the command line flattens the tree: each leaf field is
``--field-name`` (``--sampler-num-steps`` style only where two leaves share a name), or the name a
field asks for in its metadata (``dataclasses.field(metadata={"flag": "ddim-steps"})``), with
older names kept as ``"aliases"``. Defaults come from the nested default instances; a field's
help text is the comment written beside (or just above) it in the source; ``Literal`` fields
check their choices at parse time; booleans take ``--flag``/``--no-flag``; tuples take several
values. Expected errors leave through :func:`run_main`: one line on stderr and a non-zero exit,
no traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import re
import sys
import types
import typing
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, TypeVar

from mcia.data.fetch import REPO_ROOT  # stdlib only: the one definition of the repository root

T = TypeVar("T")


class Leaf(NamedTuple):
    """One setting of a config tree."""

    path: tuple[str, ...]  # attribute path from the root config
    field: dataclasses.Field
    ftype: Any
    default: Any
    owner: type  # the dataclass that declares the field


def _field_types(cls: type) -> dict:
    return typing.get_type_hints(cls)


def _default_instance(cls: type):
    try:
        return cls()
    except TypeError as e:  # a field without a default
        raise TypeError(f"{cls.__name__}: every config field needs a default for the command line ({e})") from e


def leaves(cls: type, default=None, path: tuple[str, ...] = (), omit: tuple[str, ...] = ()) -> Iterator[Leaf]:
    """Every leaf setting of config ``cls`` (nested dataclasses walked), with its default taken
    from the nested default instances. A nested field's metadata ``"omit"`` names sub-fields that
    are not settings there (the caller derives them, e.g. from the data)."""
    default = _default_instance(cls) if default is None else default
    hints = _field_types(cls)
    for f in dataclasses.fields(cls):
        if f.name in omit:
            continue
        ftype = hints.get(f.name, str)
        value = getattr(default, f.name)
        if dataclasses.is_dataclass(ftype):
            yield from leaves(ftype, value, path + (f.name,), tuple(f.metadata.get("omit", ())))
        else:
            yield Leaf(path + (f.name,), f, ftype, value, cls)


@functools.lru_cache(maxsize=None)
def field_comments(cls: type) -> dict[str, str]:
    """``{field: comment}`` from the class source: the ``# ...`` after a field, else the comment
    lines just above it."""
    try:
        lines = inspect.getsourcelines(cls)[0]
    except (OSError, TypeError):
        return {}
    out, above = {}, []
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("#"):
            above.append(stripped.lstrip("# ").strip())
            continue
        m = re.match(r"\s+([A-Za-z_][A-Za-z0-9_]*)\s*:[^=#]*(?:=[^#]*)?(?:#\s*(.*))?$", line)
        if m and not stripped.startswith(("def ", "return", "@")):
            comment = (m.group(2) or "").strip() or " ".join(above)
            if comment:
                out.setdefault(m.group(1), comment)
        above = []
    return out


def _flag_names(tree: list[Leaf]) -> dict[tuple[str, ...], str]:
    """Leaf path -> flag name (no dashes): the metadata's ``flag``, else the field name, prefixed
    by its parent's name where two leaves would share it."""
    named = {leaf.path: leaf.field.metadata.get("flag", leaf.path[-1]) for leaf in tree}
    counts: dict[str, int] = {}
    for name in named.values():
        counts[name] = counts.get(name, 0) + 1
    out = {}
    for leaf in tree:
        name = named[leaf.path]
        if counts[name] > 1 and "flag" not in leaf.field.metadata:
            name = "_".join(leaf.path[-2:]) if len(leaf.path) > 1 else name
        out[leaf.path] = name.replace("_", "-")
    if len(set(out.values())) != len(out):
        dup = sorted(n for n in out.values() if list(out.values()).count(n) > 1)
        raise TypeError(f"config flags collide: {dup}; give one of the fields metadata={{'flag': ...}}")
    return out


def _dest(path: tuple[str, ...]) -> str:
    return ".".join(path)


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, aliases: dict | None = None) -> None:
    """Add one flag per leaf setting of config ``cls`` (nested dataclasses flattened).
    ``aliases``: extra ``{old flag: flag}`` names this command keeps (e.g. ``{"out": "cache"}``)."""
    tree = list(leaves(cls))
    names = _flag_names(tree)
    extra: dict[str, list[str]] = {}
    for old, new in (aliases or {}).items():
        extra.setdefault(new, []).append(old)
    for leaf in tree:
        own = list(leaf.field.metadata.get("aliases", ())) + extra.get(names[leaf.path], [])
        flags = ["--" + names[leaf.path]] + ["--" + a.lstrip("-") for a in own]
        dest, default, ftype = _dest(leaf.path), leaf.default, leaf.ftype
        comment = field_comments(leaf.owner).get(leaf.path[-1], "").replace("%", "%%")
        origin, args = typing.get_origin(ftype), typing.get_args(ftype)
        if ftype is bool:
            parser.add_argument(*flags, dest=dest, action=argparse.BooleanOptionalAction, default=default,
                                help=comment or None)
            continue
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        help_text = f"{comment} (default: {shown})" if comment else f"(default: {shown})"
        kwargs: dict[str, Any] = {"dest": dest, "default": default, "help": help_text,
                                  "metavar": names[leaf.path].upper().replace("-", "_")}
        if origin is typing.Literal:
            kwargs.update(type=type(args[0]), choices=list(args), metavar="{" + ",".join(map(str, args)) + "}")
        elif origin is tuple:
            elem = args[0] if args else str
            if typing.get_origin(elem) is typing.Literal:
                kwargs.update(type=type(typing.get_args(elem)[0]), choices=list(typing.get_args(elem)))
            else:
                kwargs.update(type=elem)
            kwargs["nargs"] = "*"
        elif origin in (typing.Union, types.UnionType):
            kwargs["type"] = [a for a in args if a is not type(None)][0]
        else:
            kwargs["type"] = ftype
        parser.add_argument(*flags, **kwargs)


def _build(cls: type, values: dict[tuple[str, ...], Any], default, path: tuple[str, ...] = ()):
    hints = _field_types(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        ftype, here, value = hints.get(f.name, str), path + (f.name,), getattr(default, f.name)
        if dataclasses.is_dataclass(ftype):
            kwargs[f.name] = _build(ftype, values, value, here)
        else:
            kwargs[f.name] = values.get(here, value)  # omitted settings keep their default
    return cls(**kwargs)


def dataclass_from_args(cls: type[T], ns: argparse.Namespace) -> T:
    """Build ``cls`` from parsed arguments written by :func:`add_dataclass_arguments`."""
    values = {}
    for leaf in leaves(cls):
        v = getattr(ns, _dest(leaf.path))
        if typing.get_origin(leaf.ftype) is tuple and v is not None:
            v = tuple(v)
        values[leaf.path] = v
    return _build(cls, values, _default_instance(cls))


def parse_config(cls: type[T], argv: list[str] | None = None, description: str | None = None,
                 aliases: dict | None = None) -> T:
    """Parse a command line into config ``cls`` (``aliases``: see :func:`add_dataclass_arguments`)."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_arguments(parser, cls, aliases)
    return dataclass_from_args(cls, parser.parse_args(argv))


def command_flags(config) -> list[str]:
    """The flags that rebuild ``config`` (a config dataclass instance) from its class's defaults,
    e.g. ``["--train-steps 1200", "--prefix-prob 0.9"]``."""
    cls = type(config)
    tree = list(leaves(cls))
    names = _flag_names(tree)
    out = []
    for leaf in tree:
        value = config
        for name in leaf.path:
            value = getattr(value, name)
        if value == leaf.default:
            continue
        flag = "--" + names[leaf.path]
        if leaf.ftype is bool:
            out.append(flag if value else "--no-" + names[leaf.path])
        elif isinstance(value, tuple):
            out.append(f"{flag} {' '.join(map(str, value))}")
        else:
            out.append(f"{flag} {value}")
    return out


def config_from_dict(cls: type[T], values: dict) -> T:
    """Rebuild a (nested) config from ``dataclasses.asdict`` output; lists become tuples, and
    fields the dict lacks keep their defaults."""
    hints = _field_types(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        ftype, v = hints.get(f.name, str), values[f.name]
        if dataclasses.is_dataclass(ftype) and isinstance(v, dict):
            v = config_from_dict(ftype, v)
        elif typing.get_origin(ftype) is tuple and isinstance(v, list):
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def portable(value):
    """An absolute path inside the repository -> relative to its root; anything else unchanged."""
    if isinstance(value, str) and value.startswith("/"):
        try:
            return str(Path(value).resolve().relative_to(REPO_ROOT))
        except ValueError:
            return value
    if isinstance(value, dict):
        return {k: portable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(portable(v) for v in value)
    return value


def recorded(config) -> dict:
    """``dataclasses.asdict(config)`` for a results file: absolute paths inside the repository are
    written relative to its root, so the file reads the same in any clone."""
    return portable(dataclasses.asdict(config))


def run_main(main: Callable[[], Any]) -> None:
    """Run an entry point; expected errors (ValueError, FileNotFoundError, FloatingPointError)
    become one line on stderr and exit code 1 (2 for a NaN stop)."""
    try:
        main()
    except FloatingPointError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, FileExistsError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"error: {msg}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
