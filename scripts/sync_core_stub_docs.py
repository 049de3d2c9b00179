"""Writes the docstrings of ``python/instructmpc/_core.pyi`` from the built extension.

The Rust ``///`` comments on the pyo3 items are the one source of the extension's docstrings.
This script imports ``instructmpc._core`` and copies the runtime ``__doc__`` of each function,
class, method and property the stub declares into the stub, keeping the stub's hand-written
signatures and types. A member whose runtime docstring is the generic one of ``object`` (pyo3
documents the constructor in the class docstring, so ``__new__`` is one) gets none.

    python scripts/sync_core_stub_docs.py          # rewrite the stub
    python scripts/sync_core_stub_docs.py --check  # exit 1 naming the first stale docstring
"""

from __future__ import annotations

import argparse
import ast
import inspect
import sys
from pathlib import Path
from types import ModuleType
from typing import NamedTuple

STUB = Path(__file__).resolve().parents[1] / "python" / "instructmpc" / "_core.pyi"


class Edit(NamedTuple):
    """Replace the bytes ``[start, end)`` of the UTF-8 stub (the offsets of ``ast``) by ``new``."""

    name: str
    start: int
    end: int
    new: str


def runtime_doc(core: ModuleType, qualname: str) -> str | None:
    """The cleaned runtime docstring of ``core.<qualname>``, None when it has none of its own."""
    owner_name, _, member = qualname.partition(".")
    if not hasattr(core, owner_name):
        raise LookupError(f"{qualname}: declared in the stub but not in {core.__name__}")
    obj = getattr(core, owner_name)
    if member:
        try:
            obj = inspect.getattr_static(obj, member)
        except AttributeError:
            raise LookupError(f"{qualname}: declared in the stub but not in {core.__name__}") from None
        if isinstance(obj, (staticmethod, classmethod)):
            obj = obj.__func__
    doc = getattr(obj, "__doc__", None)
    generic = getattr(getattr(object, member or owner_name, None), "__doc__", None)
    if not doc or doc == generic:
        return None
    return inspect.cleandoc(doc)


def render(doc: str, indent: str) -> str:
    """``doc`` as a docstring literal whose continuation lines start with ``indent``."""
    if '"""' in doc:
        raise ValueError(f'a docstring holding """ cannot be written: {doc[:60]!r}')
    lines = doc.splitlines()
    # ruff format separates a closing quote of the text from the closing triple quote
    tail = " " if lines[-1].endswith('"') else ""
    prefix = "r" if "\\" in doc else ""
    if len(lines) == 1:
        return f'{prefix}"""{lines[0]}{tail}"""'
    rest = "\n".join(indent + line if line else "" for line in lines[1:])
    return f'{prefix}"""{lines[0]}\n{rest}{tail}\n{indent}"""'


def _line_starts(data: bytes) -> list[int]:
    """Byte offset of the start of each line (indexed by ``ast``'s 1-based line numbers)."""
    starts = [0, 0]
    for line in data.splitlines(keepends=True):
        starts.append(starts[-1] + len(line))
    return starts


def _docstring(node: ast.ClassDef | ast.FunctionDef) -> ast.Expr | None:
    first = node.body[0]
    if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
        return first
    return None


def _header_end(data: bytes, body_start: int) -> int:
    """Offset just after the colon that ends the header whose body starts at ``body_start``."""
    i = body_start
    while data[i - 1 : i].isspace():
        i -= 1
    if data[i - 1 : i] != b":":
        raise ValueError(f"unexpected stub layout before offset {body_start}")
    return i


def _function_edit(data: bytes, at: list[int], node: ast.FunctionDef, name: str, doc: str | None) -> Edit:
    first, last = node.body[0], node.body[-1]
    start = _header_end(data, at[first.lineno] + first.col_offset)
    end = at[last.end_lineno or last.lineno] + (last.end_col_offset or 0)
    indent = " " * (node.col_offset + 4)
    new = " ..." if doc is None else f"\n{indent}{render(doc, indent)}"
    return Edit(name, start, end, new)


def _class_edit(data: bytes, at: list[int], node: ast.ClassDef, doc: str | None) -> Edit:
    indent = " " * (node.col_offset + 4)
    current = _docstring(node)
    if doc is None:
        raise LookupError(f"{node.name}: the runtime class has no docstring")
    if current is None:  # insert one, with the blank line that follows a class docstring
        first = node.body[0]
        start = end = _header_end(data, at[first.lineno] + first.col_offset)
        return Edit(node.name, start, end, f"\n{indent}{render(doc, indent)}\n")
    start = at[current.lineno] + current.col_offset
    end = at[current.end_lineno or current.lineno] + (current.end_col_offset or 0)
    return Edit(node.name, start, end, render(doc, indent))


def edits(text: str, core: ModuleType) -> list[Edit]:
    """One edit per documented item of the stub, in the order of the stub."""
    data = text.encode("utf-8")
    tree = ast.parse(data)
    at = _line_starts(data)
    out: list[Edit] = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef):
            out.append(_function_edit(data, at, node, node.name, runtime_doc(core, node.name)))
        elif isinstance(node, ast.ClassDef):
            out.append(_class_edit(data, at, node, runtime_doc(core, node.name)))
            for member in node.body:
                if isinstance(member, ast.FunctionDef):
                    qualname = f"{node.name}.{member.name}"
                    out.append(_function_edit(data, at, member, qualname, runtime_doc(core, qualname)))
    return out


def first_mismatch(text: str, core: ModuleType) -> str | None:
    """The qualified name of the first item whose stub docstring is not the runtime one."""
    data = text.encode("utf-8")
    for e in edits(text, core):
        if data[e.start : e.end].decode("utf-8") != e.new:
            return e.name
    return None


def synced(text: str, core: ModuleType) -> str:
    """The stub text with every docstring replaced by the runtime one."""
    data = text.encode("utf-8")
    for e in sorted(edits(text, core), key=lambda e: e.start, reverse=True):
        data = data[: e.start] + e.new.encode("utf-8") + data[e.end :]
    return data.decode("utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report; exit 1 if the stub is stale")
    parser.add_argument("--stub", type=Path, default=STUB, help="the stub to sync (default: %(default)s)")
    args = parser.parse_args(argv)

    from instructmpc import _core

    text = args.stub.read_text(encoding="utf-8")
    try:
        stale = first_mismatch(text, _core)
        new = synced(text, _core)
    except (LookupError, ValueError) as err:
        print(f"{args.stub}: {err}", file=sys.stderr)
        return 2
    if args.check:
        if stale is None:
            return 0
        print(
            f"{args.stub}: the docstring of {stale} is not the runtime one of {_core.__name__} "
            f"(the Rust /// comment); run python scripts/sync_core_stub_docs.py",
            file=sys.stderr,
        )
        return 1
    if new != text:
        args.stub.write_text(new, encoding="utf-8")
        print(f"{args.stub}: docstrings synced from {_core.__file__}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
