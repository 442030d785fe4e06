"""Expressions over a run's recorded signals: a batch's metric expressions and stop rules.

An expression is a small arithmetic language over the recorded signals of one run
(:class:`sim.result.SimResult`), evaluated with NumPy:

* names: ``t`` (N,) [s]; ``q``, ``qd``, ``tau``, ``tau_cmd`` (N, n); ``x``, ``ref`` (N, m);
  ``z`` (N, n_z); every diagnostic of the law by its name (``e``, ``r``, ``ys``, ``singular``
  for Chapters 3-4; ``xE``, ``xE_norm``, ``f_env``, ``E_op`` ... for teleoperation), also as
  ``diag.NAME``; ``t_end`` (the last sample's time [s]) and ``pi``;
* operators: ``+ - * / ** %``, comparisons (element by element), ``&``, ``|``, ``~`` and
  ``and``/``or``/``not`` (element by element too); indexing ``e[:, 0]``, ``e[-1]`` and masks
  ``e[t > t_end - 10]``;
* functions: ``norm`` (over the last axis: one value per sample), ``abs``, ``sqrt``, ``exp``,
  ``log``, ``rms``, ``mean``, ``max``, ``min``, ``std``, ``sum`` (over everything),
  ``final`` and ``first`` (the last and the first sample), ``integral`` (trapezoidal over ``t``,
  of one value per sample), ``percentile(a, p)``.

A *metric* reduces to one number, e.g. ``rms(norm(e)[t > t_end - 10])`` (the rms of |e| over
the last 10 s). A *stop rule* gives one truth value per sample, e.g. ``norm(e) > 0.1`` or
``singular > 0``. Nothing else is evaluated: no attribute but ``diag.NAME``, no other call, no
import; :func:`check` refuses what the language does not have, naming it.
"""

from __future__ import annotations

import ast
from collections.abc import Callable
from typing import Any

import numpy as np

Array = np.ndarray


class ExpressionError(ValueError):
    """An expression the language does not have, or one that does not fit its signals."""


def _rms(a: Any) -> float:
    a = np.asarray(a, float)
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


def _integral(a: Any, t: Array) -> float:
    a = np.asarray(a, float)
    if a.shape != t.shape:
        raise ExpressionError(f"integral: give one value per sample ({t.shape[0]}), got shape {a.shape} "
                              "(e.g. integral(norm(e)))")
    return float(np.sum(0.5 * (a[1:] + a[:-1]) * np.diff(t))) if a.size > 1 else 0.0


def _reduce(fn: Callable[[Array], Any]) -> Callable[[Any], float]:
    def f(a: Any) -> float:
        a = np.asarray(a, float)
        return float(fn(a)) if a.size else float("nan")
    return f


FUNCTIONS: dict[str, Callable[..., Any]] = {
    "norm": lambda a: np.linalg.norm(np.asarray(a, float), axis=-1) if np.ndim(a) > 1 else np.abs(np.asarray(a, float)),
    "abs": np.abs, "sqrt": np.sqrt, "exp": np.exp, "log": np.log,
    "rms": _rms, "mean": _reduce(np.mean), "max": _reduce(np.max), "min": _reduce(np.min), "std": _reduce(np.std),
    "sum": _reduce(np.sum),
    "final": lambda a: np.asarray(a)[-1], "first": lambda a: np.asarray(a)[0],
    "percentile": lambda a, p: float(np.percentile(np.asarray(a, float), p)),
    # integral takes t from the signals: bound in evaluate()
}
_ALL_FUNCTIONS = (*FUNCTIONS, "integral")
_BINOPS: dict[type, Callable[[Any, Any], Any]] = {
    ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply, ast.Div: np.divide, ast.Pow: np.power,
    ast.Mod: np.mod, ast.BitAnd: np.logical_and, ast.BitOr: np.logical_or,
}
_CMPOPS: dict[type, Callable[[Any, Any], Any]] = {
    ast.Lt: np.less, ast.LtE: np.less_equal, ast.Gt: np.greater, ast.GtE: np.greater_equal,
    ast.Eq: np.equal, ast.NotEq: np.not_equal,
}


def _parse(expr: str) -> ast.Expression:
    if not isinstance(expr, str) or not expr.strip():
        raise ExpressionError(f"expression {expr!r}: give a formula over the signals, e.g. 'rms(norm(e))'")
    try:
        tree = ast.parse(expr.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"expression {expr!r}: not a formula ({exc.msg})") from None
    return tree


def check(expr: str) -> set[str]:
    """Parse ``expr`` and refuse what the language does not have; the signal names it uses."""
    names: set[str] = set()
    for node in ast.walk(_parse(expr)):
        if isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in _ALL_FUNCTIONS:
                what = ast.unparse(node.func)
                raise ExpressionError(f"expression {expr!r}: {what!r} is not a function of the language; "
                                      f"functions: {', '.join(_ALL_FUNCTIONS)}")
            if node.keywords:
                raise ExpressionError(f"expression {expr!r}: functions take no keyword arguments")
        elif isinstance(node, ast.Attribute):
            if not (isinstance(node.value, ast.Name) and node.value.id == "diag"):
                raise ExpressionError(f"expression {expr!r}: {ast.unparse(node)!r}: the only attributes are diag.NAME")
            names.add(node.attr)
        elif isinstance(node, ast.Name):
            if node.id not in _ALL_FUNCTIONS and node.id != "diag":
                names.add(node.id)
        elif isinstance(node, ast.Constant):
            if not isinstance(node.value, int | float) or isinstance(node.value, bool):
                raise ExpressionError(f"expression {expr!r}: {node.value!r}: only numbers are allowed as constants")
        elif not isinstance(node, ast.Expression | ast.BinOp | ast.UnaryOp | ast.Compare | ast.BoolOp | ast.Subscript
                                   | ast.Slice | ast.Tuple | ast.Load | ast.operator | ast.unaryop | ast.cmpop
                                   | ast.boolop):
            raise ExpressionError(f"expression {expr!r}: {type(node).__name__} is not part of the language")
        if isinstance(node, ast.BinOp) and type(node.op) not in _BINOPS:
            raise ExpressionError(f"expression {expr!r}: operator {type(node.op).__name__} is not part of the language")
    return names


def signals(res: Any) -> dict[str, Any]:
    """The names an expression can use for the run ``res`` (a :class:`sim.result.SimResult`)."""
    out: dict[str, Any] = {k: np.asarray(getattr(res, k)) for k in ("t", "q", "qd", "tau", "tau_cmd", "x", "ref", "z")}
    for k, v in res.diag.items():
        out.setdefault(k, np.asarray(v))
    out["t_end"] = float(res.t[-1]) if len(res.t) else 0.0
    out["pi"] = float(np.pi)
    return out


def evaluate(expr: str, env: dict[str, Any], diag: dict[str, Any] | None = None) -> Any:
    """The value of ``expr`` over the signals ``env`` (:func:`signals`)."""
    tree = _parse(expr)
    check(expr)
    known = sorted(k for k in env if k not in ("pi",))

    def ev(node: ast.AST) -> Any:
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.Name):
            if node.id not in env:
                raise ExpressionError(f"expression {expr!r}: no signal {node.id!r} in this run; signals: {', '.join(known)}")
            return env[node.id]
        if isinstance(node, ast.Attribute):
            d = diag if diag is not None else env
            if node.attr not in d:
                raise ExpressionError(f"expression {expr!r}: no diagnostic {node.attr!r}; diagnostics: {', '.join(sorted(d))}")
            return d[node.attr]
        if isinstance(node, ast.BinOp):
            return _BINOPS[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp):
            v = ev(node.operand)
            if isinstance(node.op, ast.USub):
                return np.negative(v)
            if isinstance(node.op, ast.UAdd):
                return v
            return np.logical_not(v)  # not, ~
        if isinstance(node, ast.BoolOp):
            vals = [ev(v) for v in node.values]
            f = np.logical_and if isinstance(node.op, ast.And) else np.logical_or
            out = vals[0]
            for v in vals[1:]:
                out = f(out, v)
            return out
        if isinstance(node, ast.Compare):
            left, out = ev(node.left), None
            for op, comp in zip(node.ops, node.comparators, strict=True):
                right = ev(comp)
                r = _CMPOPS[type(op)](left, right)
                out = r if out is None else np.logical_and(out, r)
                left = right
            return out
        if isinstance(node, ast.Subscript):
            v = np.asarray(ev(node.value))
            return v[ev(node.slice)]
        if isinstance(node, ast.Slice):
            return slice(*(None if p is None else int(ev(p)) for p in (node.lower, node.upper, node.step)))
        if isinstance(node, ast.Tuple):
            return tuple(ev(e) for e in node.elts)
        if isinstance(node, ast.Call):
            assert isinstance(node.func, ast.Name)
            args = [ev(a) for a in node.args]
            if node.func.id == "integral":
                if len(args) != 1:
                    raise ExpressionError(f"expression {expr!r}: integral takes one argument")
                return _integral(args[0], np.asarray(env["t"], float))
            return FUNCTIONS[node.func.id](*args)
        raise ExpressionError(f"expression {expr!r}: {type(node).__name__} is not part of the language")

    try:
        with np.errstate(all="ignore"):
            return ev(tree)
    except ExpressionError:
        raise
    except (IndexError, ValueError, TypeError) as exc:
        raise ExpressionError(f"expression {expr!r}: {exc}") from None


def metric(expr: str, env: dict[str, Any]) -> float:
    """A metric: ``expr`` reduced to one number (NaN when it has no samples to reduce)."""
    v = np.asarray(evaluate(expr, env), float)
    if v.size != 1:
        raise ExpressionError(f"metric {expr!r} gives {v.size} values (shape {v.shape}); reduce it to one, "
                              f"e.g. rms(...), max(...) or final(...)")
    return float(v.reshape(()))


def first_stop(expr: str, env: dict[str, Any]) -> int | None:
    """A stop rule: the first sample where ``expr`` holds, or None."""
    v = np.asarray(evaluate(expr, env))
    n = len(env["t"])
    if v.shape != (n,):
        raise ExpressionError(f"stop rule {expr!r} gives shape {v.shape}; it must give one truth value per sample "
                              f"({n}), e.g. 'norm(e) > 0.1'")
    hit = np.flatnonzero(v.astype(bool))
    return int(hit[0]) if hit.size else None


__all__ = ["FUNCTIONS", "ExpressionError", "check", "evaluate", "first_stop", "metric", "signals"]
