"""A small name -> factory registry, shared by models, encoders and datasets.

Follows timm's pattern: a variant is a small registered function; ``create(name, **kwargs)``
builds it and ``names(pattern)`` lists what exists. A registry may name the modules that register
into it (``modules``): they are imported when a name is first asked for, one after another until
it is there (all of them to list the names), so a command imports only the model family it
builds, and what that family needs: building ConViTac imports no timm.
"""

from __future__ import annotations

import fnmatch
import importlib
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from convitac.errors import UserError

F = TypeVar("F", bound=Callable[..., Any])


class Registry:
    """Maps names to factories for one kind of thing (``"model"``, ``"dataset"``, ...)."""

    def __init__(self, kind: str, modules: Sequence[str] = ()) -> None:
        self.kind = kind
        self._factories: dict[str, Callable[..., Any]] = {}
        self._modules = list(modules)  # imported in order until a name asked for is registered

    def _load(self, name: str | None = None) -> None:
        """Import the registering modules until ``name`` is registered (``None``: all)."""
        for module in self._modules:
            if name is not None and name in self._factories:
                return
            importlib.import_module(module)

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
        if name not in self._factories:
            self._load(name)  # all of them when none registers it: the message lists the names
        try:
            return self._factories[name]
        except KeyError:
            raise UserError(
                f"unknown {self.kind} {name!r}; available: {', '.join(sorted(self._factories))}"
            ) from None

    def create(self, name: str, **kwargs: Any) -> Any:
        return self.get(name)(**kwargs)

    def names(self, pattern: str = "*") -> list[str]:
        self._load()
        return sorted(n for n in self._factories if fnmatch.fnmatch(n, pattern))

    def __contains__(self, name: object) -> bool:
        if isinstance(name, str) and name not in self._factories:
            self._load(name)
        return name in self._factories

    def __len__(self) -> int:
        self._load()
        return len(self._factories)


# ConViTac and its controls first: a name of theirs imports no baseline (and so no timm).
MODELS = Registry("model", modules=("convitac.models.convitac", "convitac.models.baselines"))
ENCODERS = Registry("encoder", modules=("convitac.models.contrastive",))
DATASETS = Registry("dataset")
