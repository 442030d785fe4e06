"""What the command line's commands share: the input errors, argument types, the progress
bar, the figures' mode and the quick answer to an unknown scenario."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    pass  # imported where used: a name error answers before numpy loads


#: the errors that mean bad input (exit code 2, the message on stderr): every one of the
#: project's input errors (GainError, ScenarioError, RobotError, SubtaskError, pydantic's
#: ValidationError) is a ValueError, an unknown name a KeyError. Named by their bases so that
#: an error answers without importing the packages that define them (the robots' kernels).
INPUT_ERRORS: tuple[type[Exception], ...] = (ValueError, KeyError)


def progress_bar(desc: str, disable: bool):
    """A tqdm bar on stderr (percent of simulated time) and the callback that advances it."""
    from tqdm import tqdm

    bar = tqdm(total=100, desc=desc, unit="%", file=sys.stderr, disable=disable)
    done = [0]

    def progress(frac: float) -> None:
        k = int(frac * 100)
        bar.update(k - done[0])
        done[0] = k

    return bar, progress


def figures_mode(args: argparse.Namespace) -> str:
    from teletune.figure_job import default_mode

    return args.figures or default_mode(args.json)


def finite(text: str) -> float:
    """An argparse type: a finite number (NaN and infinity are refused, naming the value)."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r}: a finite number is needed")
    return v


def builtin_ids() -> list[str] | None:
    """The built-in scenario ids, from the package's folder without importing it (so a misspelt
    id is answered before the kernels and the models load); None where it cannot be found."""
    import importlib.util

    spec = importlib.util.find_spec("scenarios")
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(next(iter(spec.submodule_search_locations))) / "builtin"
    return sorted(p.stem for p in folder.glob("*.toml"))


def unknown_scenario(cmd: str, name: str) -> int | None:
    """Exit code 2 and the message when ``name`` is neither a file (it has a suffix) nor a
    built-in id (:func:`builtin_ids`); None when it may be one."""
    if Path(name).suffix:
        return None
    known = builtin_ids()
    if known is None or name in known:
        return None
    print(f"teletune {cmd}: unknown scenario {name!r}; built-in scenarios: {', '.join(known)}", file=sys.stderr)
    return 2


__all__ = ["INPUT_ERRORS", "builtin_ids", "figures_mode", "finite", "progress_bar", "unknown_scenario"]
