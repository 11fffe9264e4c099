"""Static values of a scenario: Python objects that ride through jit, grad and vmap
without being traced (hashed by identity), and values built the first time they are
needed."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["Ref", "Deferred"]


class Ref:
    """Holds a Python object as a static pytree field, hashed and compared by identity
    (so a mesh rides along through jit/vmap without being traced or broadcast)."""

    __slots__ = ("obj",)

    def __init__(self, obj):
        self.obj = obj

    def __hash__(self):
        return id(self.obj)

    def __eq__(self, other):
        return isinstance(other, Ref) and other.obj is self.obj


class Deferred:
    """A value built the first time it is asked for."""

    def __init__(self, build: Callable[[], Any]):
        self._build = build
        self._value = None

    def get(self) -> Any:
        if self._value is None:
            self._value = self._build()
        return self._value
