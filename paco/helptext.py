"""Help text from docstrings: the docs written under dataclass fields, as plain text."""

from __future__ import annotations

import ast
import inspect
import re
import textwrap

_LITERAL = re.compile(r"``([^`]+?)``")
_REFERENCE = re.compile(r"(?::[\w:]+:)?`([^`]+?)`")


def plain_text(doc: str) -> str:
    """``doc`` without its reStructuredText inline markup, for ``--help``: a ``literal``
    becomes 'literal' and a `reference` (or :role:`reference`) its bare name, where a terminal
    would otherwise show the backticks as typed."""
    return _REFERENCE.sub(r"\1", _LITERAL.sub(r"'\1'", doc))


def attribute_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of a dataclass, on one line."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {field.target.id: " ".join(doc.value.value.split())
            for field, doc in zip(body, body[1:], strict=False)
            if isinstance(field, ast.AnnAssign) and isinstance(field.target, ast.Name)
            and isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant)
            and isinstance(doc.value.value, str)}
