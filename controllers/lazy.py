"""Modules loaded on first use (the standard library's :class:`importlib.util.LazyLoader`).

The laws' gain schemas and option models are plain pydantic: validating a scenario (the
command line's ``--set``, a REST body) needs them and nothing else. The compiled kernels
(0.4 s to import their compiler here), scipy and the robots' models are loaded the first time
something of theirs is used, so that an input error answers in about the time of
``import numpy, pydantic``, and a process that runs a law loads its kernels then.

    L = lazy_import("controllers.law_kernels")   # nothing loaded yet
    L.law_eval(...)                        # controllers.law_kernels executes here, once
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from types import ModuleType


def lazy_import(name: str) -> ModuleType:
    """The module ``name`` (dotted, absolute), executed at its first attribute access; the
    module itself if it is loaded already. Its parent package is imported now (it is what
    finds the module), and gets the module as its attribute, as ``import name`` gives it."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ModuleNotFoundError(f"no module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    parent, _, child = name.rpartition(".")
    if parent:
        setattr(sys.modules[parent], child, module)
    return module
