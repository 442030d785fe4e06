"""Laws that run as a compiled kernel of :mod:`controllers.law_kernels`, beside their NumPy reference.

A :class:`KernelLaw` packs its gains and settings into the arrays the kernel takes
(:meth:`KernelLaw.kernel_params`); :meth:`KernelLaw.compute` evaluates the kernel and
:meth:`KernelLaw.reference_compute` the same law written in plain NumPy from the thesis's
equations (the kernel's reference, compared in the tests; it runs when ``compiled`` is False).
The compiled simulator (:mod:`sim._fast`) and the realtime worker's compiled tick
(:func:`server.realtime._fast_tick.arm_tick`) take any KernelLaw on a closed-form robot.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from .base import Array, Law, LawOutput
from .lazy import lazy_import

if TYPE_CHECKING:
    from . import law_kernels as L
else:
    L = lazy_import("controllers.law_kernels")  # the compiled kernels: loaded when a law is first built


class KernelLaw(Law):
    """A single-arm law with a compiled kernel (``law_id`` in :func:`controllers.law_kernels.law_eval`)."""

    #: the name of the law's id in controllers.law_kernels (CH3, CH4, CH5, CH6, PD)
    kernel: ClassVar[str] = ""
    G: np.ndarray  # packed gains for the kernel (set by _pack)
    cfg: np.ndarray  # packed integer configuration
    S: np.ndarray  # sub-task rows (one zero row: none)
    lim: np.ndarray  # joint limits (2, n)
    #: False: :meth:`compute` evaluates :meth:`reference_compute` (plain NumPy) instead of the kernel
    compiled: bool = True

    def _pack(self) -> None:
        """Set ``G`` and ``cfg`` from the gains and settings."""
        raise NotImplementedError

    def _init_kernel(self) -> None:
        """For laws without sub-tasks: no sub-task rows, the limits, the packed gains; the kernel
        only for closed-form robots (a URDF robot runs the NumPy reference)."""
        from .subtasks import limits_array

        self.S = np.zeros((1, L.SUB_COLS))
        self.lim = limits_array(self.robot)
        self.compiled = self.robot.model_id >= 0
        self._pack()

    def with_gains(self, updates: Mapping[str, Any]) -> Law:
        new = super().with_gains(updates)
        assert isinstance(new, KernelLaw)
        new._pack()
        return new

    @cached_property
    def law_id(self) -> int:
        """The law's id in :func:`controllers.law_kernels.law_eval` (the constant named ``kernel``),
        looked up once per law (``compute`` reads it every tick)."""
        return int(getattr(L, self.kernel))

    def kernel_params(self) -> tuple[Any, ...]:
        """(law id, the law robot's model id and packed parameters, packed gains G, configuration,
        sub-task rows S, joint limits): what ``controllers.law_kernels.law_eval`` takes besides the
        state, as compiled loops pass it."""
        return self.law_id, self.robot.model_id, self.robot.P, self.G, self.cfg, self.S, self.lim

    @property
    def kernel_ready(self) -> bool:
        """Whether compiled loops can run this law's kernel (compiled, closed-form robot, and
        ``compute`` not overridden, e.g. by a test's wrapper)."""
        return self.compiled and self.robot.model_id >= 0 and type(self).compute is KernelLaw.compute

    def compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        if not self.compiled:
            return self.reference_compute(t, q, qd, ref, z)
        from .generated import units as _units

        ref = np.asarray(ref, float)
        tau, zdot, diag = _units.LAW_EVAL[self.law_id, self.robot.model_id](
            self.robot.P, float(t),
            np.ascontiguousarray(q, float), np.ascontiguousarray(qd, float),
            np.ascontiguousarray(ref[:3], float), np.ascontiguousarray(z, float),
            self.G, self.cfg, self.S, self.lim,
        )
        return LawOutput(tau, zdot, self.split_diag(diag))

    def reference_compute(self, t: float, q: Array, qd: Array, ref: Array, z: Array) -> LawOutput:
        """The law in plain NumPy from the thesis's equations: same outputs and diagnostics."""
        raise NotImplementedError

    def split_diag(self, diag: Array) -> dict[str, Any]:
        """Named diagnostics from the kernel's flat array (also used on recorded arrays)."""
        out: dict[str, Any] = {}
        i = 0
        for name, size in self.diag_layout():
            out[name] = diag[..., i : i + size] if size > 1 else diag[..., i]
            i += size
        return out

    def diag_layout(self) -> list[tuple[str, int]]:
        """(name, size) of each diagnostic, in the kernel's order."""
        raise NotImplementedError

    @property
    def n_diag(self) -> int:
        return sum(s for _, s in self.diag_layout())


__all__ = ["KernelLaw"]
