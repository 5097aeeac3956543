"""Command lines of the training scripts, from their argument dataclasses (CleanRL style).

Every field of the dataclass becomes ``--field-name`` with the field's default; the string
literal under a field is its ``--help`` text; booleans take ``--flag`` / ``--no-flag``.

>>> from dataclasses import dataclass
>>> @dataclass
... class A:
...     steps: int = 10
...     '''optimiser steps'''
...     quiet: bool = False
>>> vars(dataclass_parser(A, "demo", "").parse_args(["--steps", "3", "--quiet"]))
{'steps': 3, 'quiet': True}
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools

__all__ = ["dataclass_parser", "field_docs"]


def field_docs(cls: type) -> dict[str, str]:
    """The string literal under each annotated field of ``cls`` (empty if the source is unavailable)."""
    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in itertools.pairwise(body):
        named = isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
        if named and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = str(nxt.value.value)  # type: ignore[union-attr]
    return docs


def dataclass_parser(cls: type, prog: str, description: str) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with one flag per field of the dataclass ``cls`` (types from the defaults)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        help_text = f"{docs.get(f.name, '')} (default {f.default!r})".replace("%", "%%")
        if isinstance(f.default, bool):
            parser.add_argument(
                flag, action=argparse.BooleanOptionalAction, default=f.default, help=help_text
            )
        else:
            parser.add_argument(flag, type=type(f.default), default=f.default, help=help_text)
    return parser
