"""Typed values from strings, for command lines and ``STAGE.FIELD=VALUE`` overrides."""

from __future__ import annotations

import typing
from typing import Any, Callable

__all__ = ["field_caster"]


def field_caster(tp: Any) -> Callable[[str], Any]:
    """A function turning a string into a value of the annotation ``tp``.

    ``tuple[X, ...]`` takes comma-separated values; ``Optional[X]`` takes ``none``/``null``/empty as ``None``.
    """
    origin = typing.get_origin(tp)
    if origin is tuple:
        (inner, *_rest) = typing.get_args(tp)
        return lambda s: tuple(inner(x.strip()) for x in s.split(",") if x.strip())
    if origin is typing.Union:  # Optional[X]
        inner = next(a for a in typing.get_args(tp) if a is not type(None))
        return lambda s: None if s.lower() in ("none", "null", "") else field_caster(inner)(s)
    return tp
