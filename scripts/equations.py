"""Write docs/equations.md: every thesis equation the code cites, and where.

The code cites the thesis's equations by number, e.g. ``(3.15)``, in docstrings and at the
implementing line. This script finds every citation (chapters 2-8) in the library and the tests
and lists, per equation, the functions that cite it, split three ways:

* **kernel**: compiled code (a module that uses numba);
* **Python / NumPy**: the rest of the library (the laws' NumPy references, the models, the
  simulator, the server);
* **tests**: the tests that check it.

    python scripts/equations.py            # rewrite docs/equations.md
    python scripts/equations.py --check    # exit 1 if docs/equations.md is not current

tests/test_docs.py runs the check, so the page follows the code.
"""

from __future__ import annotations

import argparse
import ast
import io
import re
import sys
import tokenize
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LIBRARY = ("robots", "controllers", "sim", "scenarios", "server", "teletune")
OUT = ROOT / "docs" / "equations.md"
#: "(3.15)", "(8.19)-(8.20)": chapters 2-8 of the thesis
CITATION = re.compile(r"\(([2-8])\.([1-9]\d?)\)")

HEADER = """# Thesis equations in the code

Every equation of the thesis that the code cites, and the functions that cite it: the
compiled kernel, the Python or NumPy code (the laws' NumPy references, the models, the
simulator and server), and the tests that check it. Generated from the citations in the
sources by `python scripts/equations.py` (the suite checks that this page is current); a
function that cites a range such as (8.19)-(8.20) is listed under both ends.

"""


def _functions(tree: ast.AST) -> list[tuple[int, int, str]]:
    """(first line, last line, dotted name) of every function and class, outermost first."""
    out: list[tuple[int, int, str]] = []

    def walk(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                out.append((child.lineno, child.end_lineno or child.lineno, name))
                walk(child, name + ".")
            else:
                walk(child, prefix)

    walk(tree, "")
    return out


def _where(path: Path) -> str:
    mod = path.relative_to(ROOT).with_suffix("").as_posix().replace("/", ".")
    return mod[: -len(".__init__")] if mod.endswith(".__init__") else mod


def _cited(text: str) -> list[tuple[int, re.Match[str]]]:
    """(line, match) of each citation in a comment or a string (docstrings, messages): not in
    code, where ``wait(2.5)`` is a call."""
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type in (tokenize.COMMENT, tokenize.STRING) or getattr(tokenize, "FSTRING_MIDDLE", -1) == tok.type:
            for i, line in enumerate(tok.string.splitlines()):
                out += [(tok.start[0] + i, m) for m in CITATION.finditer(line)]
    return out


def citations() -> dict[str, dict[str, set[str]]]:
    """equation -> column ("kernel", "python", "tests") -> {"module.function", ...}."""
    table: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
    files = [p for pkg in (*LIBRARY, "tests") for p in sorted((ROOT / pkg).rglob("*.py"))]
    for path in files:
        text = path.read_text()
        if not CITATION.search(text):
            continue
        column = "tests" if path.parts[len(ROOT.parts)] == "tests" else (
            "kernel" if re.search(r"\b(numba|njit)\b", text) else "python")
        funcs = _functions(ast.parse(text))
        module = _where(path)
        for lineno, m in _cited(text):
            inner = [name for a, b, name in funcs if a <= lineno <= b]
            where = f"{module}.{inner[-1]}" if inner else module
            table[f"{m.group(1)}.{m.group(2)}"][column].add(where)
    return table


def render() -> str:
    table = citations()
    rows = ["| equation | kernel | Python / NumPy | tests |", "| --- | --- | --- | --- |"]
    for eq in sorted(table, key=lambda e: tuple(int(x) for x in e.split("."))):
        cells = [", ".join(f"`{w}`" for w in sorted(table[eq][c])) or "-" for c in ("kernel", "python", "tests")]
        rows.append(f"| ({eq}) | {' | '.join(cells)} |")
    return HEADER + "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--check", action="store_true", help="exit 1 if docs/equations.md is not current")
    args = p.parse_args(argv)
    text = render()
    if args.check:
        if not OUT.exists() or OUT.read_text() != text:
            print(f"{OUT.relative_to(ROOT)} is not current: run python scripts/equations.py", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(ROOT)}: {text.count(chr(10)) - HEADER.count(chr(10)) - 2} equations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
