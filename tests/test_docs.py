"""The documentation follows the code: docs/equations.md lists every thesis equation the code
cites (scripts/equations.py writes it from the citations), and the page is current."""

import runpy
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_equations_page_is_current_and_lists_every_cited_equation():
    p = subprocess.run([sys.executable, "scripts/equations.py", "--check"], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    eq = runpy.run_path(str(ROOT / "scripts" / "equations.py"))
    table = eq["citations"]()
    page = (ROOT / "docs" / "equations.md").read_text()
    assert {"3.15", "4.10", "5.14", "6.7", "7.13", "8.24"} <= set(table)  # one of each law's chapter
    for e in table:
        assert f"| ({e}) |" in page, e
    # the kernel of equation 3.15 and its tests are found
    assert any(w.startswith("controllers.law_kernels") for w in table["3.15"]["kernel"])
    assert table["3.15"]["tests"]


def test_a_citation_is_a_number_in_a_comment_or_a_string():
    """What counts as a citation: a number in a comment or a string, not a call's argument.
    (The numbers are written as (N.M) only inside ``text``, so this file cites none itself.)"""
    eq = runpy.run_path(str(ROOT / "scripts" / "equations.py"))
    cite = "({}.{})".format
    text = f"def f():\n    return 1  # {cite(3, 15)} and {cite(8, 19)}-{cite(8, 20)}\n\nx = g({2.5})\n"
    found = [(line, m.group(0)) for line, m in eq["_cited"](text)]
    assert found == [(2, cite(3, 15)), (2, cite(8, 19)), (2, cite(8, 20))]  # a call's argument is not one
