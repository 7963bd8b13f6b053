"""One registry of model families and variants, as timm's `create_model` / `list_models`.

Each family module registers its variants as data (a config object plus the family's builder);
everything else in the toolkit builds models by name through `create_model`.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol


class ModelConfig(Protocol):
    """What every family's config exposes to the registry."""

    @property
    def name(self) -> str: ...

    @property
    def family(self) -> str: ...


@dataclass(frozen=True)
class ModelEntry:
    """A registered variant: its default config and the family builder that makes it."""

    config: Any
    builder: Callable[..., Any]


_REGISTRY: dict[str, ModelEntry] = {}


class UnknownModelError(KeyError):
    """A model name that no family registered."""

    def __str__(self) -> str:
        return str(self.args[0])


def register_model(config: ModelConfig, builder: Callable[..., Any]) -> None:
    """Register one variant; a name may be registered once."""
    if config.name in _REGISTRY:
        raise ValueError(f"model {config.name!r} is already registered")
    _REGISTRY[config.name] = ModelEntry(config=config, builder=builder)


def list_models(pattern: str = "*") -> list[str]:
    """Registered variant names matching a glob, sorted."""
    return sorted(n for n in _REGISTRY if fnmatch.fnmatchcase(n, pattern))


def get_model_config(name: str, **overrides: Any) -> Any:
    """The variant's config with `overrides` applied (None values are ignored)."""
    try:
        entry = _REGISTRY[name]
    except KeyError:
        known = ", ".join(list_models())
        raise UnknownModelError(f"unknown model {name!r} (known: {known})") from None
    changes = {k: v for k, v in overrides.items() if v is not None}
    return replace(entry.config, **changes) if changes else entry.config


def create_model(name: str, *, checkpoint: str | None = None, **overrides: Any) -> Any:
    """Build a variant by name; `checkpoint` loads weights, otherwise weights are random."""
    config = get_model_config(name, **overrides)
    return _REGISTRY[name].builder(config, checkpoint=checkpoint)
