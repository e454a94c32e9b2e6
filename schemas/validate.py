"""Type and range checks for the YAML inputs: every failure is one InputError with the key path and
the expected type, so a typo or a wrong-typed value never reaches a stage as a traceback.

YAML gives us ``bool`` as a subclass of ``int`` and accepts ``1e-3`` only as a string unless it has a
dot (``1.0e-3``), so the checks are explicit about both: a bool is never a number, and a string is
never silently converted.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from schemas.errors import InputError

EXTENSION_PREFIXES = ("x-", "x_")
"""Top-level keys other tools may add to a YAML file without being an error (kept, never read by us)."""


def describe(value: Any) -> str:
    """A short description of what the YAML held, for "expected X, got Y" messages."""
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return f"a boolean ({value})"
    if isinstance(value, str):
        text = value if len(value) <= 40 else value[:37] + "..."
        return f"a string {text!r}"
    if isinstance(value, (int, float)):
        return f"the number {value!r}"
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    return f"a {type(value).__name__}"


def nearest(name: str, known: Iterable[str]) -> str | None:
    """The known key closest to ``name`` (difflib), or None when nothing is close."""
    hits = difflib.get_close_matches(str(name), sorted(known), n=1, cutoff=0.6)
    return hits[0] if hits else None


def check_keys(data: Mapping[str, Any], known: Iterable[str], *, file: Path | str | None, prefix: str = "",
               allow_extensions: bool = False) -> None:
    """InputError naming the first unknown key of ``data`` and the nearest known one."""
    known = tuple(known)
    for name in data:
        if name in known:
            continue
        if allow_extensions and isinstance(name, str) and name.startswith(EXTENSION_PREFIXES):
            continue
        hint = nearest(str(name), known)
        what = f"unknown key {name!r}" + (f"; did you mean {hint!r}?" if hint else
                                          f"; expected one of {', '.join(known)}")
        raise InputError(what, file=file, key=f"{prefix}{name}")


def mapping(value: Any, *, file: Path | str | None, key: str, required: bool = True) -> dict[str, Any]:
    """``value`` as a mapping (an empty one for a missing optional section)."""
    if value is None and not required:
        return {}
    if not isinstance(value, Mapping):
        raise InputError(f"expected a mapping, got {describe(value)}", file=file, key=key)
    return dict(value)


def string(value: Any, *, file: Path | str | None, key: str) -> str:
    """A non-empty string."""
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"expected a non-empty string, got {describe(value)}", file=file, key=key)
    return value


def number(value: Any, *, file: Path | str | None, key: str, minimum: float | None = None,
           maximum: float | None = None, above: float | None = None, integer: bool = False) -> float:
    """A finite number (never a bool or a string) within the given bounds.

    ``minimum`` / ``maximum`` are inclusive, ``above`` exclusive; ``integer`` wants a whole number
    (an int, or a float like ``640.0``).
    """
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"expected {kind}, got {describe(value)}", file=file, key=key)
    if not math.isfinite(float(value)):
        raise InputError(f"expected a finite number, got {value!r}", file=file, key=key)
    if integer and float(value) != int(value):
        raise InputError(f"expected an integer, got {value!r}", file=file, key=key)
    if minimum is not None and value < minimum:
        raise InputError(f"expected {kind} >= {minimum:g}, got {value!r}", file=file, key=key)
    if maximum is not None and value > maximum:
        raise InputError(f"expected {kind} <= {maximum:g}, got {value!r}", file=file, key=key)
    if above is not None and value <= above:
        raise InputError(f"expected {kind} > {above:g}, got {value!r}", file=file, key=key)
    return float(value)


def numbers(value: Any, shape: tuple[int, ...], *, file: Path | str | None, key: str) -> np.ndarray:
    """A (nested) list of finite numbers of exactly ``shape``, as float64."""
    what = "a list of " + " x ".join(str(n) for n in shape) + " numbers"
    if not isinstance(value, (list, tuple)):
        raise InputError(f"expected {what}, got {describe(value)}", file=file, key=key)

    def flat(v: Any, depth: int) -> None:
        if depth < len(shape):
            if not isinstance(v, (list, tuple)):
                raise InputError(f"expected {what}, got {describe(v)} inside", file=file, key=key)
            for item in v:
                flat(item, depth + 1)
        elif isinstance(v, bool) or not isinstance(v, (int, float)):
            raise InputError(f"expected {what}, got {describe(v)} inside", file=file, key=key)

    flat(value, 0)
    try:
        arr = np.asarray(value, dtype=np.float64)
    except ValueError:  # ragged rows
        raise InputError(f"expected {what}, got rows of different lengths", file=file, key=key) from None
    if arr.shape != shape:
        raise InputError(f"expected {what}, got shape {arr.shape}", file=file, key=key)
    if not np.all(np.isfinite(arr)):
        raise InputError("contains NaN or infinite values", file=file, key=key)
    return arr
