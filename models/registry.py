"""One registry of model families, variants and task families, as timm's `create_model` /
`list_models`.

Each family module registers its variants as data (a config object plus the family's builder);
everything else in the toolkit builds models by name through `create_model`. A model family
also says which keys a catalog's `[models.X]` entry may add (and how they become overrides), and
a task family says what each of its `[services.X]` declares (frame sizes, scene limits): the
catalog stays generic. Registering must stay light (no torch): builders import what they need.
"""

from __future__ import annotations

import fnmatch
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol, TypeGuard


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


@dataclass(frozen=True)
class ModelFamily:
    """What the catalog asks of a model family: the keys a `[models.X]` entry may hold besides
    `architecture`, and `overrides`, which checks them (ValueError with a one-line reason) and
    returns what `create_model(architecture, **overrides)` takes. `check_weights(config, path)`
    reads a weights file and checks it fits the model (a ValueError if not), returning what a
    profile records (with `path` and `sha256`): run before anything is measured."""

    name: str
    keys: tuple[str, ...]
    overrides: Callable[[Mapping[str, Any]], dict[str, Any]]
    check_weights: Callable[[Any, str], Any] | None = None


@dataclass(frozen=True)
class TaskFamily:
    """What every service of a task declares: `keys`, checked by `declared` (ValueError with a
    one-line reason), which returns the declared values (a camera's frame size, say); and
    what its cloud configurations may send (`placements`) and how (`codecs`: codec formats)."""

    name: str
    keys: tuple[str, ...]
    declared: Callable[[Mapping[str, Any]], dict[str, Any]]
    placements: tuple[str, ...] = ()
    codecs: tuple[str, ...] = ()


_REGISTRY: dict[str, ModelEntry] = {}
_FAMILIES: dict[str, ModelFamily] = {}
_TASKS: dict[str, TaskFamily] = {}


class UnknownModelError(KeyError):
    """A model name that no family registered."""

    def __str__(self) -> str:
        return str(self.args[0])


def is_int(value: Any) -> TypeGuard[int]:
    """An integer, and not a boolean (TOML's `true` is not a count): for catalog checks."""
    return type(value) is int


def register_model(config: ModelConfig, builder: Callable[..., Any]) -> None:
    """Register one variant; a name may be registered once."""
    if config.name in _REGISTRY:
        raise ValueError(f"model {config.name!r} is already registered")
    _REGISTRY[config.name] = ModelEntry(config=config, builder=builder)


def register_family(family: ModelFamily) -> None:
    """Register a model family's catalog keys; without one a model entry holds only its
    architecture."""
    if family.name in _FAMILIES:
        raise ValueError(f"model family {family.name!r} is already registered")
    _FAMILIES[family.name] = family


def register_task(task: TaskFamily) -> None:
    """Register what the services of a task family declare."""
    if task.name in _TASKS:
        raise ValueError(f"task family {task.name!r} is already registered")
    _TASKS[task.name] = task


def model_family(name: str) -> ModelFamily:
    """The family's catalog keys (none, for a family that registered no `ModelFamily`)."""
    return _FAMILIES.get(name) or ModelFamily(name, (), lambda _: {})


def task_family(name: str) -> TaskFamily | None:
    return _TASKS.get(name)


def list_task_families() -> list[str]:
    return sorted(_TASKS)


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


def count_parameters(name: str) -> int:
    """A variant's parameter count, built on torch's meta device (no memory, no weights)."""
    import torch

    with torch.device("meta"):
        model = create_model(name)
    return sum(p.numel() for p in model.parameters())
