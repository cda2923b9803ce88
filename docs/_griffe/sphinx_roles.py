"""A griffe extension for the API reference: the project's docstrings as mkdocstrings shows them.

The docstrings are written for readers of the source (Google sections, Sphinx-style roles,
``#:`` comments on constants, trailing comments on dataclass fields).  This extension, run
by mkdocstrings-python while it loads the packages (``mkdocs.yml``), changes nothing in the
source; it rewrites what the site shows:

- ``:func:`simulate```, ``:class:`~mecanum_jax.State```, ``:data:`NOISE_KEYS``` and the
  other roles become cross-references to the documented object where there is one
  (resolved in the scope of the object whose docstring it is), and plain code otherwise.
  The references are *optional* autorefs, so a role naming something the site does not
  document (a private helper, a module) shows as code instead of failing the strict build.
- a constant with no docstring takes the ``#:`` comment lines above it, and a class field
  with no docstring its trailing comment (units, shapes), as Sphinx's autodoc would.
- the lazily loaded exports of ``identification`` (its ``_EXPORTS`` table, PEP 562) become
  aliases of the package, so that ``::: identification.fit_runs`` renders under the name
  users import.
- a reST literal-block marker ``::`` at the end of a paragraph becomes ``:`` (the indented
  block after it is a code block in Markdown already).
"""

from __future__ import annotations

import ast
import re
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(func|class|meth|attr|data|const|mod|exc|obj):`(?P<target>[^`]+)`")
_LITERAL_MARKER = re.compile(r"(\S)::(\n\s*\n)")
_KINDS_WITH_MEMBERS = (griffe.Kind.MODULE, griffe.Kind.CLASS)


def _walk(obj):
    """Every object (not alias) under ``obj``, ``obj`` included."""
    yield obj
    for member in list(obj.members.values()):
        if member.is_alias:
            continue
        if member.kind in _KINDS_WITH_MEMBERS or member.kind in (griffe.Kind.FUNCTION, griffe.Kind.ATTRIBUTE):
            yield from _walk(member)


def _lookup(root, path: str):
    """The object or alias at dotted ``path`` below the package ``root``, or None."""
    parts = path.split(".")
    if parts[0] != root.name:
        return None
    obj = root
    for name in parts[1:]:
        members = obj.members if not obj.is_alias else _safe_members(obj)
        if members is None or name not in members:
            return None
        obj = members[name]
    return obj


def _safe_members(alias):
    try:
        return alias.members
    except (griffe.AliasResolutionError, griffe.CyclicAliasError):
        return None


def _identifier(found) -> str:
    """The canonical path of ``found`` (an alias's target path, without resolving it)."""
    return found.target_path if found.is_alias else found.path


def _resolve(obj, target: str, root) -> str | None:
    """The identifier a role's ``target`` names, seen from the docstring of ``obj``."""
    target = target.strip().lstrip("~").strip("()")
    if target.startswith("."):
        target = target.lstrip(".")
    head = target.split(".")[0]
    if head in ("mecanum_jax", "identification"):
        found = _lookup(root, target) if head == root.name else None
        return _identifier(found) if found is not None else target
    scopes = []
    scope = obj
    while scope is not None:
        if scope.kind in _KINDS_WITH_MEMBERS:
            scopes.append(scope.path)
        scope = scope.parent
    for base in scopes:
        found = _lookup(root, f"{base}.{target}")
        if found is not None:
            return _identifier(found)
    return None


def _replace_roles(obj, text: str, root) -> str:
    def replace(match: re.Match) -> str:
        raw = match["target"]
        shown = raw.strip()
        if shown.startswith("~"):
            shown = shown.lstrip("~").split(".")[-1]
        shown = shown.lstrip(".")
        identifier = _resolve(obj, raw, root)
        code = f"<code>{shown}</code>"
        if identifier is None:
            return code
        return f'<autoref identifier="{identifier}" optional>{code}</autoref>'

    return _ROLE.sub(replace, text)


def _table_rows(text: str) -> dict[str, str]:
    """Rows of the reST simple tables in ``text`` whose first column is a literal
    (````name````): name -> "[unit] meaning" (the other columns, continuation lines joined)."""
    border = re.compile(r"^\s*=+(\s+=+)+\s*$")
    rows: dict[str, list[str]] = {}
    starts, current = None, None
    for line in text.splitlines():
        if border.match(line):
            starts = [m.start() for m in re.finditer(r"=+", line)]
            continue
        if not line.strip():  # a table ends at a blank line
            starts, current = None, None
            continue
        if starts is None:
            continue
        cells = [line[a:b].strip() for a, b in zip(starts, starts[1:] + [len(line)])]
        name = re.fullmatch(r"``(\w+)``", cells[0])
        if name:
            current = name.group(1)
            rows[current] = [c for c in cells[1:] if c]
        elif current is not None and not cells[0]:
            rows[current].append(line.strip())
    return {name: (f"[{parts[0]}] " + " ".join(parts[1:]) if len(parts) > 1 else " ".join(parts))
            for name, parts in rows.items() if parts}


def _comment_docstring(attr) -> str | None:
    """``#:`` lines just above ``attr``; for a class field, its row in a reST table of the
    module docstring (``params.py``), else its trailing ``# ...`` comment."""
    try:
        lines = attr.lines_collection[attr.filepath]
    except (ValueError, OSError, KeyError, TypeError):
        return None
    if not lines or attr.lineno is None:
        return None
    above = []
    i = attr.lineno - 2
    while 0 <= i < len(lines) and lines[i].strip().startswith("#:"):
        above.insert(0, lines[i].strip()[2:].strip())
        i -= 1
    if above:
        return " ".join(above)
    if attr.parent is not None and attr.parent.kind is griffe.Kind.CLASS:
        module_doc = attr.module.docstring
        if module_doc is not None:
            row = _table_rows(module_doc.value).get(attr.name)
            if row:
                return row
        line = lines[attr.lineno - 1] if attr.lineno <= len(lines) else ""
        if "#" in line:
            comment = line.split("#", 1)[1].strip()
            comment = re.sub(r"noqa(: ?[A-Z0-9, ]+)?( -- )?", "", comment).strip(" -")
            if comment:
                return comment
    return None


class SphinxRoles(griffe.Extension):
    """See the module docstring."""

    def on_package(self, *, pkg: griffe.Module, loader: Any = None, **kwargs: Any) -> None:
        if pkg.name == "identification":
            self._lazy_exports(pkg)
        for obj in _walk(pkg):
            if obj.docstring is None and obj.kind is griffe.Kind.ATTRIBUTE:
                text = _comment_docstring(obj)
                if text:
                    obj.docstring = griffe.Docstring(text, lineno=obj.lineno, endlineno=obj.lineno, parent=obj,
                                                     parser=griffe.Parser.google)
            if obj.docstring is not None:
                value = _replace_roles(obj, obj.docstring.value, pkg)
                obj.docstring.value = _LITERAL_MARKER.sub(r"\1:\2", value)

    @staticmethod
    def _lazy_exports(pkg: griffe.Module) -> None:
        exports = pkg.members.get("_EXPORTS")
        if exports is None or exports.is_alias or exports.value is None:
            return
        try:
            table = ast.literal_eval(str(exports.value))
        except (ValueError, SyntaxError):
            return
        for name, module in table.items():
            if name not in pkg.members:
                pkg.set_member(name, griffe.Alias(name, f"{pkg.path}.{module}.{name}", parent=pkg))
