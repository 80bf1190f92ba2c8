"""The MkDocs hook of the site (``hooks:`` in ``mkdocs.yml``): ``on_files`` adds one API
reference page per package (``api/solvers.md``, ``api/micropump_env.md``, ``api/agents.md``:
every public module, rendered by mkdocstrings from its docstrings). It reads the sources
without importing them; it lives outside the installed package, beside the task-page
generator (``docs/_scripts/gen_task_pages.py``)."""

from __future__ import annotations

import ast
from pathlib import Path

API_PACKAGES = ("solvers", "micropump_env", "agents")


def cell(text: str) -> str:
    """Text for a Markdown table cell (pipes escaped)."""
    return str(text).replace("|", "\\|")


def public_modules(root: str | Path, package: str) -> list[tuple[str, str]]:
    """(dotted name, first line of its docstring) of every public module of ``package``
    under ``root`` (no name part starting with an underscore except ``__init__``, which
    stands for its package), read without importing."""
    out = []
    base = Path(root)
    for path in sorted((base / package).rglob("*.py")):
        parts = list(path.relative_to(base).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(p.startswith("_") for p in parts):
            continue
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
        out.append((".".join(parts), doc.strip().split("\n\n")[0].replace("\n", " ")))
    return out


def api_page(root: str | Path, package: str) -> str:
    """The API reference page of ``package``: a table of its public modules, then each
    module's docstrings (mkdocstrings)."""
    mods = public_modules(root, package)
    rows = [[f"[`{m}`](#{m})", cell(doc.replace("``", "`"))] for m, doc in mods]
    table = "\n".join(["| module | summary |", "|---|---|"]
                      + [f"| {link} | {doc} |" for link, doc in rows])
    lines = [f"# `{package}` API reference", "",
             "Generated from the docstrings of every public module (the names in each "
             "module's `__all__`).", "", table, ""]
    for m, _ in mods:
        lines += [f"::: {m}", ""]
    return "\n".join(lines)


def on_files(files, config):
    """MkDocs hook: add ``api/<package>.md`` for each of ``API_PACKAGES``."""
    from mkdocs.structure.files import File

    root = Path(config.config_file_path).parent
    for package in API_PACKAGES:
        files.append(File.generated(config, f"api/{package}.md",
                                    content=api_page(root, package)))
    return files


__all__ = ["API_PACKAGES", "api_page", "cell", "on_files", "public_modules"]
