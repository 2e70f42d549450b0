"""Command lines generated from frozen config dataclasses, one flag per field.

Every entry point mirrors its config one to one: ``--field-name VALUE`` for each field, with the
field's default and type; booleans take ``--flag``/``--no-flag``; tuples take several values.
Expected errors leave through :func:`run_main`: one line on stderr and a non-zero exit, no
traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from typing import Any, Callable, TypeVar

T = TypeVar("T")


def _field_type(cls: type, field: dataclasses.Field) -> Any:
    hints = typing.get_type_hints(cls)
    return hints.get(field.name, str)


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, prefix: str = "") -> None:
    """Add one flag per field of dataclass ``cls`` (nested dataclasses are flattened)."""
    for f in dataclasses.fields(cls):
        ftype = _field_type(cls, f)
        name = prefix + f.name
        flag = "--" + name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None  # type: ignore[misc]
        )
        if dataclasses.is_dataclass(ftype):
            add_dataclass_arguments(parser, ftype, prefix=name + ".")
            continue
        origin = typing.get_origin(ftype)
        args = typing.get_args(ftype)
        if ftype is bool:
            parser.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=default)
        elif origin is tuple:
            elem = args[0] if args else str
            parser.add_argument(flag, dest=name, nargs="*", type=elem, default=default,
                                help=f"(default: {' '.join(map(str, default or ()))})")
        elif origin is typing.Union or str(origin) == "types.UnionType":
            inner = [a for a in args if a is not type(None)][0]
            parser.add_argument(flag, dest=name, type=inner, default=default, help=f"(default: {default})")
        else:
            parser.add_argument(flag, dest=name, type=ftype, default=default, help=f"(default: {default})")


def dataclass_from_args(cls: type[T], ns: argparse.Namespace, prefix: str = "") -> T:
    """Build ``cls`` from parsed arguments written by :func:`add_dataclass_arguments`."""
    values = {}
    for f in dataclasses.fields(cls):
        ftype = _field_type(cls, f)
        name = prefix + f.name
        if dataclasses.is_dataclass(ftype):
            values[f.name] = dataclass_from_args(ftype, ns, prefix=name + ".")
        else:
            v = getattr(ns, name)
            if typing.get_origin(ftype) is tuple and v is not None:
                v = tuple(v)
            values[f.name] = v
    return cls(**values)


def parse_config(cls: type[T], argv: list[str] | None = None, description: str | None = None) -> T:
    """Parse a command line into config ``cls``."""
    parser = argparse.ArgumentParser(description=description)
    add_dataclass_arguments(parser, cls)
    return dataclass_from_args(cls, parser.parse_args(argv))


def run_main(main: Callable[[], Any]) -> None:
    """Run an entry point; expected errors (ValueError, FileNotFoundError, FloatingPointError)
    become one line on stderr and exit code 1 (2 for a NaN stop)."""
    try:
        main()
    except FloatingPointError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"error: {msg}", file=sys.stderr)
        sys.exit(1)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
