"""Experiment batches: a base scenario and a sweep over its settings, expanded into runs.

A :class:`BatchSpec` (TOML or JSON, a frozen pydantic model) names a base scenario (a built-in
id or a full model), a sweep and the metrics to keep:

* ``grid``: every combination of the listed values, ``{"gains.Kr": [1, 2], "gains.alpha": [1, 5]}``;
* ``random``: ``samples`` seeded draws, each parameter ``uniform`` (low, high), ``normal``
  (mean, std) or ``log_uniform`` (low, high > 0);
* ``list``: the runs given one by one, ``[{"gains.Kr": 1}, {"gains.Kr": 3, "duration": 2}]``.

A parameter is any override path (:func:`scenarios.with_overrides`): a gain, the initial
state (``q0``), a trajectory or operator setting, ``mode``, ``rate``, ``duration``. Each run
is validated as its scenario when the batch is expanded, so a bad value is refused before
anything runs, naming the run, the path and the value. The same spec always expands into
the same runs (seeded with ``numpy.random.default_rng(seed)``).
"""

from __future__ import annotations

import itertools
from typing import Annotated, Any, Literal

import numpy as np
import pydantic
from pydantic import Field, FiniteFloat

from . import ScenarioError, _confine, available, load, parse, with_overrides
from .models import ArmScenario, TeleopScenario
from .signals import ExpressionError, check, first_stop, metric, signals

_CONFIG = pydantic.ConfigDict(extra="forbid", frozen=True)
#: the most runs a batch may have (each is validated when the batch is expanded: ~5 ms each)
MAX_RUNS = 10000
Value = FiniteFloat | int | str | bool | tuple[FiniteFloat, ...]


class Grid(pydantic.BaseModel):
    """Every combination of the values (the first parameter varies slowest)."""

    model_config = _CONFIG
    type: Literal["grid"] = "grid"
    params: dict[str, tuple[Value, ...]] = Field(min_length=1)

    @pydantic.field_validator("params")
    @classmethod
    def _non_empty(cls, v: dict[str, tuple[Any, ...]]) -> dict[str, tuple[Any, ...]]:
        for k, vals in v.items():
            if not vals:
                raise ValueError(f"params.{k}: give at least one value")
        return v


class Distribution(pydantic.BaseModel):
    """One parameter's distribution: uniform and log_uniform on [low, high], normal (mean, std)."""

    model_config = _CONFIG
    dist: Literal["uniform", "normal", "log_uniform"]
    low: FiniteFloat | None = None
    high: FiniteFloat | None = None
    mean: FiniteFloat | None = None
    std: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] | None = None

    @pydantic.model_validator(mode="after")
    def _bounds(self) -> Distribution:
        if self.dist == "normal":
            if self.mean is None or self.std is None:
                raise ValueError("dist = 'normal' needs mean and std")
        else:
            if self.low is None or self.high is None or not self.low <= self.high:
                raise ValueError(f"dist = {self.dist!r} needs low <= high, got low = {self.low}, high = {self.high}")
            if self.dist == "log_uniform" and self.low <= 0:
                raise ValueError(f"dist = 'log_uniform' needs low > 0, got {self.low}")
        return self

    def draw(self, rng: np.random.Generator) -> float:
        if self.dist == "normal":
            assert self.mean is not None and self.std is not None
            return float(rng.normal(self.mean, self.std))
        assert self.low is not None and self.high is not None
        if self.dist == "uniform":
            return float(rng.uniform(self.low, self.high))
        return float(np.exp(rng.uniform(np.log(self.low), np.log(self.high))))


class RandomSamples(pydantic.BaseModel):
    """``samples`` seeded draws of every parameter (Monte Carlo)."""

    model_config = _CONFIG
    type: Literal["random"] = "random"
    samples: int = Field(ge=1, le=MAX_RUNS)
    seed: int = 0
    params: dict[str, Distribution] = Field(min_length=1)


class RunList(pydantic.BaseModel):
    """The runs one by one, each a set of overrides."""

    model_config = _CONFIG
    type: Literal["list"] = "list"
    runs: tuple[dict[str, Value], ...] = Field(min_length=1, max_length=MAX_RUNS)


Sweep = Annotated[Grid | RandomSamples | RunList, Field(discriminator="type")]


class BatchSpec(pydantic.BaseModel):
    """A batch: ``scenario`` (built-in id or model), ``sweep``, the ``metrics`` to keep
    (summary keys of ``teletune run --json``; empty: all), metric ``expressions`` over the
    recorded signals by name (``{e_rms_last_10s = "rms(norm(e)[t > t_end - 10])"}``) and
    ``stop`` rules (``["norm(e) > 0.1"]``: a run is cut at the first sample where one holds,
    status ``stopped``); the language is :mod:`scenarios.signals`."""

    model_config = _CONFIG
    name: str = Field("batch", pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    scenario: str | dict[str, Any]
    sweep: Sweep
    metrics: tuple[str, ...] = ()
    expressions: dict[Annotated[str, Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]{0,63}$")], str] = {}
    stop: tuple[str, ...] = ()
    mode: Literal["simulate", "realtime"] = Field(
        "simulate", description="simulate: offline, as fast as the machine allows, runs in parallel; realtime: one "
        "run at a time through the realtime worker on the simulated device")
    rate_hz: float = Field(1000.0, gt=0, le=20000, allow_inf_nan=False, description="the realtime loop's rate [Hz]")

    @pydantic.field_validator("expressions")
    @classmethod
    def _expressions(cls, v: dict[str, str]) -> dict[str, str]:
        for name, expr in v.items():
            try:
                check(expr)
            except ExpressionError as exc:
                raise ValueError(f"expressions.{name}: {exc}") from None
        return v

    @pydantic.field_validator("stop")
    @classmethod
    def _stop(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for i, expr in enumerate(v):
            try:
                check(expr)
            except ExpressionError as exc:
                raise ValueError(f"stop.{i}: {exc}") from None
        return v

    def probe(self, files: Any = None) -> None:
        """Evaluate the expressions and stop rules on a short run of the base scenario (20
        samples): a name the run does not record, or a metric that is not one number, raises
        ScenarioError naming the field. ``files``: as for :meth:`base`."""
        if (not self.expressions and not self.stop) or self.mode == "realtime":
            return  # a realtime batch's names are those of the telemetry: server.batches.probe_realtime
        from .run import run

        base = self.base(files)
        period = 1.0 / base.rate if base.rate else base.dt
        if isinstance(base, ArmScenario) and base.mode == "continuous":
            period = base.dt
        self.check_signals(signals(run(with_overrides(base, {"duration": 20 * period}, files=files)).result))

    def check_signals(self, env: dict[str, Any]) -> None:
        """Evaluate the expressions and stop rules over the signals ``env`` of a short run: a
        name it does not have, or a metric that is not one number, raises ScenarioError naming
        the field (the offline probe above; the realtime one in ``server.batches``)."""
        for name, expr in self.expressions.items():
            try:
                metric(expr, env)
            except ExpressionError as exc:
                raise ScenarioError(f"expressions.{name}: {exc}") from None
        for i, expr in enumerate(self.stop):
            try:
                first_stop(expr, env)
            except ExpressionError as exc:
                raise ScenarioError(f"stop.{i}: {exc}") from None

    def base(self, files: Any = None) -> ArmScenario | TeleopScenario:
        """The base scenario model, its files as given. ``files``: the only directory it may
        name files in (the server's data directory, :mod:`scenarios.files`): then ``scenario``
        must be a built-in id or a model (not a file to load), and every file the model names
        is checked (ScenarioError naming the field) before anything opens it."""
        if isinstance(self.scenario, str):
            if files is not None and self.scenario not in available():
                raise ScenarioError(f"scenario = {self.scenario!r}: allowed: a built-in scenario's id "
                                    f"({', '.join(available())}) or a scenario model")
            return load(self.scenario)
        sc = parse(self.scenario)
        if files is not None:
            _confine(sc, files)
        return sc

    def runs(self, files: Any = None) -> list[dict[str, Any]]:
        """The overrides of every run, in order, each validated as its scenario (about 5 ms a
        run): a bad one raises ScenarioError naming the run. ``files``: as for :meth:`base`, and
        every run's files checked too, before it is built."""
        out = self.expand()
        base = self.base(files)
        self.probe(files)
        for i, r in enumerate(out):
            try:
                with_overrides(base, r, files=files)
            except ValueError as exc:  # ScenarioError, GainError, ...
                raise ScenarioError(f"run {i} ({r}): {exc}") from None
        return out

    def expand(self) -> list[dict[str, Any]]:
        """The overrides of every run, in order, not validated (for a batch already checked by
        :meth:`runs`)."""
        sw = self.sweep
        out: list[dict[str, Any]]
        if isinstance(sw, Grid):
            n = int(np.prod([len(v) for v in sw.params.values()]))
            if n > MAX_RUNS:
                raise ScenarioError(f"sweep.params: the grid has {n} runs; allowed: at most {MAX_RUNS} per batch")
            keys = list(sw.params)
            out = [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*sw.params.values())]
        elif isinstance(sw, RandomSamples):
            rng = np.random.default_rng(sw.seed)
            out = [{k: d.draw(rng) for k, d in sw.params.items()} for _ in range(sw.samples)]
        else:
            out = [dict(r) for r in sw.runs]
        return [{k: (list(v) if isinstance(v, tuple) else v) for k, v in r.items()} for r in out]


def load_batch(path: str) -> BatchSpec:
    """A batch spec from a TOML or JSON file (errors name the field and the value)."""
    import json
    import tomllib
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"batch file {path!r} does not exist")
    text = p.read_text()
    data = json.loads(text) if p.suffix == ".json" else tomllib.loads(text)
    try:
        return BatchSpec.model_validate(data)
    except pydantic.ValidationError as exc:
        raise ScenarioError(f"{path}: " + "; ".join(
            f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']} (got {e.get('input')!r})" for e in exc.errors())) from None


__all__ = ["MAX_RUNS", "BatchSpec", "Distribution", "Grid", "RandomSamples", "RunList", "load_batch"]
