"""A small name -> factory registry, shared by models, encoders and datasets.

Follows timm's pattern: a variant is a small registered function; ``create(name, **kwargs)``
builds it and ``names(pattern)`` lists what exists.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable
from typing import Any, TypeVar

from convitac.errors import UserError

F = TypeVar("F", bound=Callable[..., Any])


class Registry:
    """Maps names to factories for one kind of thing (``"model"``, ``"dataset"``, ...)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._factories: dict[str, Callable[..., Any]] = {}

    def register(self, name: str | None = None) -> Callable[[F], F]:
        """Decorator: ``@MODELS.register()`` registers a factory under its ``__name__``."""

        def decorator(fn: F) -> F:
            key = name or fn.__name__
            if key in self._factories:
                raise ValueError(f"{self.kind} {key!r} is already registered")
            self._factories[key] = fn
            return fn

        return decorator

    def get(self, name: str) -> Callable[..., Any]:
        try:
            return self._factories[name]
        except KeyError:
            raise UserError(
                f"unknown {self.kind} {name!r}; available: {', '.join(sorted(self._factories))}"
            ) from None

    def create(self, name: str, **kwargs: Any) -> Any:
        return self.get(name)(**kwargs)

    def names(self, pattern: str = "*") -> list[str]:
        return sorted(n for n in self._factories if fnmatch.fnmatch(n, pattern))

    def __contains__(self, name: object) -> bool:
        return name in self._factories

    def __len__(self) -> int:
        return len(self._factories)


MODELS = Registry("model")
ENCODERS = Registry("encoder")
DATASETS = Registry("dataset")
