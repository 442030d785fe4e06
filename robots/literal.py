"""Compiled functions that pick their implementation by an integer id, at compile time when the
id is a literal.

``define("mass", "q, P", {0: omni_mass, 2: rrr_mass}, doc)`` makes ``mass(model, q, P)``:

* called with an integer *literal* for the id (a constant in the compiled caller, or an argument
  the caller got as a literal, passed on), it is that one implementation: the caller's compiled
  unit holds nothing of the others, and only what runs is compiled;
* called with a run-time id (an int64 from Python or from an array), it picks among all of them
  at run time (all compiled in).

Built from a stub with a numba ``overload`` that prefers literal types, and a public compiled
wrapper (callable from Python; inlined into compiled callers, so it costs them no call). The
ids of the robots (:mod:`robots.dispatch`) and of the laws (:mod:`controllers.law_kernels`) work
this way; the entry points that fix them per unit are in each package's ``generated/units.py``.
"""

from __future__ import annotations

from typing import Any

import numba as nb
from numba import types
from numba.core.errors import TypingError
from numba.extending import overload


def define(name: str, params: str, kernels: dict[int, Any], doc: str, module: str, id_name: str = "model") -> Any:
    """The compiled ``name(id_name, params...)`` over ``kernels`` {id: compiled function taking
    ``params``}; ``module`` names its home in error messages."""
    ns: dict[str, Any] = {f"k{i}": f for i, f in kernels.items()}
    # the generated code's names are its own (``_mass_id``, ``_mass_1``...): these wrappers are
    # inlined at numba's IR level, and a parameter named like a local of the caller (a ``model``
    # tuple in server.realtime._fast_tick.teleop_tick) made the inlined code clobber the caller's SSA
    # variables: the record's last writes were lost (tests/test_worker.py caught it)
    n_par = len([p for p in params.split(",") if p.strip()])
    id_name_shown, id_name = id_name, f"_{name}_id"
    params = ", ".join(f"_{name}_{j}" for j in range(n_par))
    head = f"{id_name}, {params}" if params else id_name
    chain = "".join(f"    {'if' if j == 0 else 'elif'} {id_name} == {i}:\n        return k{i}({params})\n"
                    for j, i in enumerate(kernels))
    exec(f"def generic({head}):\n{chain}    raise ValueError('unknown {id_name_shown} id')\n", ns)
    # the stub's own body runs only where nothing is compiled (NUMBA_DISABLE_JIT=1, the
    # interpreted baseline of benchmarks/ch3_study.py): compiled callers get the overload below
    exec(f"def _{name}({head}):\n    return generic({head})\n", ns)
    stub = ns[f"_{name}"]
    for i in kernels:
        exec(f"def lit{i}({head}):\n    return k{i}({params})\n", ns)

    def typer(ident: Any, *_: Any) -> Any:
        if isinstance(ident, types.IntegerLiteral):
            if ident.literal_value not in kernels:
                raise TypingError(f"{module}.{name}: unknown {id_name_shown} id {ident.literal_value}; "
                                  f"known: {sorted(kernels)}")
            return ns[f"lit{ident.literal_value}"]
        return ns["generic"]

    ns["typer"], ns["stub"] = typer, stub
    exec(f"def typing({head}):\n    return typer({head})\n", ns)
    overload(stub, inline="always", prefer_literal=True)(ns["typing"])
    exec(f"def {name}({head}):\n    return stub({head})\n", ns)
    pub = ns[name]
    pub.__doc__ = f"{doc}; {id_name_shown}: the id (a literal: that implementation only)."
    pub.__module__ = module
    pub.__qualname__ = name
    # not cached itself (its source is generated): inlined into its compiled callers, which are
    return nb.njit(inline="always")(pub)
