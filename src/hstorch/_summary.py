"""Small text helpers: one-line reprs for the containers of arrays (a default dataclass repr prints every
number), counts, name suggestions."""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Iterable
from typing import Any


def _value(v: Any) -> str:
    shape, dtype = getattr(v, "shape", None), getattr(v, "dtype", None)
    if shape is not None and dtype is not None:  # numpy array or torch tensor
        kind = str(dtype).removeprefix("torch.")
        return f"[{', '.join(map(str, shape))}] {kind}"
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def shapes_repr(obj: Any) -> str:
    """``Name(field=[shape] dtype, ...)``: arrays by their shape, other fields as they are; None left out."""
    parts = [f"{f.name}={_value(v)}" for f in dataclasses.fields(obj)
             if f.repr and (v := getattr(obj, f.name)) is not None]
    return f"{type(obj).__name__}({', '.join(parts)})"


def count(n: int, noun: str) -> str:
    """``1 track``, ``2 tracks``."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def did_you_mean(names: Iterable[str], known: Iterable[str]) -> str:
    """``"; did you mean 'hidden'?"`` for the first of ``names`` with a close match in ``known``, else ``""``."""
    known = sorted(known)
    for name in names:
        if close := difflib.get_close_matches(name, known, n=2):
            return f"; did you mean {' or '.join(map(repr, close))}?"
    return ""
