"""The configuration catalog: a user-editable TOML file of models, codecs, tasks and services
that expands to every (service, configuration) pair the toolkit profiles and compiles.

Configuration IDs are stable: `{model}-vehicle` for on-vehicle models and
`{model}-{placement}-{codec}` for cloud ones (e.g. `ed4-input-jpeg50`).

The catalog is generic: a model entry's keys besides `architecture` are checked by its model
family, a service's keys besides `task` and `slo_ms` by its task family (see models.registry),
which also says which placements and codec formats its cloud configurations may use.
Reading a catalog imports no torch.
"""

from __future__ import annotations

import difflib
import fnmatch
import hashlib
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from formats.documents import load_toml
from formats.errors import FormatError
from formats.tables import CODEC_FORMATS
from models.registry import (
    UnknownModelError,
    get_model_config,
    is_int,
    list_task_families,
    model_family,
    task_family,
)

SCHEMA_VERSION = 1
#: What each table may hold; any other key is an error (a typo would otherwise be ignored).
TOP_LEVEL_KEYS = ("schema_version", "models", "codecs", "tasks", "services")
#: Model and service entries add the keys their model or task family declares.
MODEL_KEYS = ("architecture",)
CODEC_KEYS = ("format", "quality", "level")
TASK_KEYS = ("family", "slo_ms", "vehicle", "cloud", "placements", "codecs")
SERVICE_KEYS = ("task", "slo_ms")
#: Table keys appear in configuration IDs (`{model}-{placement}-{codec}`): no `-`.
KEY_PATTERN = re.compile(r"^[a-z0-9_]+$")


class CatalogError(ValueError):
    """A catalog that cannot be used; the message names the file and the entry."""


@dataclass(frozen=True)
class ModelRef:
    """A catalog model: a short key bound to a registered architecture, with the entry's
    family keys as written (`options`) and as `create_model(architecture, **overrides)` takes
    them (None values keep the architecture's own)."""

    key: str
    architecture: str
    family: str
    options: Mapping[str, Any]
    overrides: Mapping[str, Any]


@dataclass(frozen=True)
class Codec:
    """How a payload travels: raw bytes, PNG, JPEG at a quality, float16 or zstd (tracks)."""

    key: str
    format: str
    quality: int | None = None  # JPEG 1-100
    level: int | None = None  # PNG 0-9; None keeps cv2's defaults


@dataclass(frozen=True)
class Configuration:
    """One way to run a task: a model on a side, and for the cloud what is sent and how."""

    id: str
    task: str
    model: str
    side: str
    placement: str | None = None
    codec: str | None = None


@dataclass(frozen=True)
class Service:
    """A task on one sensor stream, with its SLO and candidate configurations; `family` is the
    task's family and `declared` what the service declares for it (a camera's frame size)."""

    name: str
    task: str
    family: str
    slo_ms: float
    configurations: tuple[Configuration, ...]
    declared: Mapping[str, Any]


@dataclass(frozen=True)
class Catalog:
    path: str
    sha256: str
    models: Mapping[str, ModelRef]
    codecs: Mapping[str, Codec]
    services: Mapping[str, Service]

    def select(
        self, services: Iterable[str] | None = None, configs: str = "*"
    ) -> list[tuple[Service, Configuration]]:
        """(service, configuration) pairs, filtered by service names and comma-separated
        config-id globs (`config_patterns`); CatalogError for a pattern matching nothing."""
        names = list(services) if services is not None else list(self.services)
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise CatalogError(f"service {', '.join(twice)} named twice")
        unknown = [n for n in names if n not in self.services]
        if unknown:
            raise CatalogError(
                f"unknown service {', '.join(unknown)} (catalog has {', '.join(self.services)})"
            )
        patterns = config_patterns(configs)
        offered = [c for n in names for c in self.services[n].configurations]
        for pattern in patterns:
            if not any(fnmatch.fnmatchcase(c.id, pattern) for c in offered):
                raise CatalogError(_no_match(pattern, [c.id for c in offered]))
        return [
            (self.services[n], c)
            for n in names
            for c in self.services[n].configurations
            if config_matches(c.id, patterns)
        ]


def config_patterns(configs: str) -> tuple[str, ...]:
    """`--configs`: comma-separated config-id globs (as `--services` takes names)."""
    patterns = tuple(p.strip() for p in configs.split(","))
    if not all(patterns):
        raise CatalogError(f"configuration globs {configs!r}: an empty pattern (a stray comma?)")
    return patterns


def config_matches(config_id: str, patterns: Iterable[str]) -> bool:
    return any(fnmatch.fnmatchcase(config_id, p) for p in patterns)


def _no_match(pattern: str, ids: list[str]) -> str:
    """A pattern that matches nothing, with the ids it comes closest to."""
    unique = list(dict.fromkeys(ids))
    close = difflib.get_close_matches(pattern, unique, n=3, cutoff=0.6)
    hint = f"closest: {', '.join(close)}" if close else f"ids look like {', '.join(unique[:2])}"
    return (
        f"configuration glob {pattern!r} matches no configuration of the selected services "
        f"({hint}; turbo-profile --list-configs lists them)"
    )


def configuration_record(service: Service, config: Configuration) -> dict[str, object]:
    """What a profile and `--list-configs` say about one (service, configuration)."""
    return {
        "service": service.name,
        "config": config.id,
        "task": config.task,
        "model": config.model,
        "side": config.side,
        "placement": config.placement,
        "codec": config.codec,
        "slo_ms": service.slo_ms,
    }


def default_catalog_path() -> Path:
    return Path(str(resources.files("models").joinpath("default_catalog.toml")))


def load_catalog(path: str | Path | None = None) -> Catalog:
    """Read and validate a catalog file (the built-in TURBO detection space by default)."""
    file = Path(path) if path is not None else default_catalog_path()
    try:
        data = file.read_bytes()
    except OSError as exc:
        raise CatalogError(f"catalog {file}: cannot read ({exc.strerror})") from None
    try:
        doc = load_toml(data.decode("utf-8"), f"catalog {file}")
    except UnicodeDecodeError as exc:
        raise CatalogError(f"catalog {file}: not valid TOML ({exc})") from None
    except FormatError as exc:
        raise CatalogError(str(exc)) from None
    try:
        return _parse(doc, str(file), hashlib.sha256(data).hexdigest())
    except CatalogError as exc:
        raise CatalogError(f"catalog {file}: {exc}") from None


def _table(doc: Mapping[str, Any], key: str, allowed: tuple[str, ...]) -> Mapping[str, Any]:
    value = doc.get(key)
    if not isinstance(value, Mapping) or not value:
        raise CatalogError(f"needs a non-empty [{key}] table")
    for name, entry in value.items():
        what = f"{key[:-1]} {name!r}"
        if not KEY_PATTERN.match(name):
            raise CatalogError(
                f"{what}: a key must match {KEY_PATTERN.pattern} (lower-case letters, digits, _)"
            )
        if not isinstance(entry, Mapping):
            raise CatalogError(f"{what} must be a table ([{key}.{name}])")
        if allowed:
            _known_keys(what, entry, allowed)
    return value


def _known_keys(what: str, entry: Mapping[str, Any], allowed: tuple[str, ...]) -> None:
    for field in entry:
        if field not in allowed:
            raise CatalogError(f"{what}: unknown key {field!r} (known: {', '.join(allowed)})")


def _slo(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CatalogError(f"{where}: slo_ms {value!r} is not a number")
    return float(value)


def _parse(doc: Mapping[str, Any], path: str, sha256: str) -> Catalog:
    version = doc.get("schema_version")
    if not is_int(version) or version != SCHEMA_VERSION:
        raise CatalogError(f"schema_version {version!r} is not {SCHEMA_VERSION}")
    _known_keys("top level", doc, TOP_LEVEL_KEYS)
    # Model and service keys depend on their family: checked entry by entry below.
    models = {k: _model(k, v) for k, v in _table(doc, "models", ()).items()}
    codecs = {k: _codec(k, v) for k, v in _table(doc, "codecs", CODEC_KEYS).items()}
    task_table = _table(doc, "tasks", TASK_KEYS)
    families = {k: _task_family(k, v) for k, v in task_table.items()}
    tasks = {
        k: _task_configurations(k, v, families[k], models, codecs) for k, v in task_table.items()
    }
    slos = {k: _slo(f"task {k!r}", v.get("slo_ms", 150)) for k, v in task_table.items()}
    services = {
        k: _service(k, v, tasks, slos, families) for k, v in _table(doc, "services", ()).items()
    }
    return Catalog(path=path, sha256=sha256, models=models, codecs=codecs, services=services)


def _model(key: str, entry: Mapping[str, Any]) -> ModelRef:
    arch = entry.get("architecture")
    if not isinstance(arch, str):
        raise CatalogError(f"model {key!r} needs an architecture")
    try:
        family = model_family(get_model_config(arch).family)
    except UnknownModelError:
        raise CatalogError(f"model {key!r} names unknown architecture {arch!r}") from None
    _known_keys(f"model {key!r}", entry, (*MODEL_KEYS, *family.keys))
    options = {k: v for k, v in entry.items() if k != "architecture"}
    try:
        overrides = family.overrides(options)
    except ValueError as exc:
        raise CatalogError(f"model {key!r}: {exc}") from None
    return ModelRef(key, arch, family.name, options, overrides)


def _codec(key: str, entry: Mapping[str, Any]) -> Codec:
    fmt = entry.get("format")
    if fmt not in CODEC_FORMATS:
        raise CatalogError(
            f"codec {key!r}: unknown format {fmt!r} (known: {', '.join(CODEC_FORMATS)})"
        )
    codec = Codec(key=key, format=fmt, quality=entry.get("quality"), level=entry.get("level"))
    if fmt == "jpeg" and not (is_int(codec.quality) and 1 <= codec.quality <= 100):
        raise CatalogError(f"codec {key!r}: JPEG quality {codec.quality!r} is outside 1-100")
    if codec.level is not None and not (
        fmt == "png" and is_int(codec.level) and 0 <= codec.level <= 9
    ):
        raise CatalogError(f"codec {key!r}: level {codec.level!r} needs format png and 0-9")
    return codec


def _names(task: str, entry: Mapping[str, Any], field: str, known: Mapping[str, Any]) -> list[str]:
    names = entry.get(field, [])
    if not isinstance(names, list):
        raise CatalogError(f"task {task!r}: {field} must be a list")
    for name in names:
        if not isinstance(name, str) or name not in known:  # a list there is unhashable
            raise CatalogError(f"task {task!r}: {field} names unknown entry {name!r}")
    return names


def _task_configurations(
    task: str,
    entry: Mapping[str, Any],
    family_name: str,
    models: Mapping[str, ModelRef],
    codecs: Mapping[str, Codec],
) -> tuple[Configuration, ...]:
    family = task_family(family_name)
    assert family is not None  # checked by _task_family
    vehicle = _names(task, entry, "vehicle", models)
    if not vehicle:
        raise CatalogError(f"task {task!r} needs at least one vehicle model (the fallback)")
    placements = entry.get("placements", [])
    if not isinstance(placements, list):
        raise CatalogError(f"task {task!r}: placements must be a list")
    for p in placements:
        if p not in family.placements:
            raise CatalogError(
                f"task {task!r}: unknown placement {p!r} "
                f"({family.name} knows {', '.join(family.placements) or 'none'})"
            )
    for key in _names(task, entry, "codecs", codecs):
        if codecs[key].format not in family.codecs:
            raise CatalogError(
                f"task {task!r}: codec {key!r} ({codecs[key].format}) does not suit "
                f"{family.name} (formats: {', '.join(family.codecs) or 'none'})"
            )
    configs = [
        Configuration(id=f"{m}-vehicle", task=task, model=m, side="vehicle") for m in vehicle
    ]
    configs += [
        Configuration(id=f"{m}-{p}-{c}", task=task, model=m, side="cloud", placement=p, codec=c)
        for m in _names(task, entry, "cloud", models)
        for p in placements
        for c in _names(task, entry, "codecs", codecs)
    ]
    seen: set[str] = set()
    for config in configs:
        if config.id in seen:
            raise CatalogError(f"task {task!r}: duplicate configuration id {config.id!r}")
        seen.add(config.id)
    return tuple(configs)


def _task_family(task: str, entry: Mapping[str, Any]) -> str:
    """The task's family: its `family` key, else its own name."""
    family = entry.get("family", task)
    if not isinstance(family, str) or task_family(family) is None:
        raise CatalogError(
            f"task {task!r}: unknown task family {family!r} "
            f"(known: {', '.join(list_task_families())}; set family = ...)"
        )
    return family


def _service(
    name: str,
    entry: Mapping[str, Any],
    tasks: Mapping[str, tuple[Configuration, ...]],
    slos: Mapping[str, float],
    families: Mapping[str, str],
) -> Service:
    task = str(entry.get("task"))
    if task not in tasks:
        raise CatalogError(f"service {name!r}: unknown task {task!r}")
    family = task_family(families[task])
    assert family is not None  # checked with the task
    _known_keys(f"service {name!r}", entry, (*SERVICE_KEYS, *family.keys))
    try:
        declared = family.declared(entry)
    except ValueError as exc:
        raise CatalogError(f"service {name!r}: {exc}") from None
    slo = _slo(f"service {name!r}", entry.get("slo_ms", slos[task]))
    if not (math.isfinite(slo) and slo > 0):  # TOML has nan and inf
        raise CatalogError(f"service {name!r}: SLO must be positive and finite, got {slo:g} ms")
    return Service(name, task, family.name, slo, tasks[task], declared)
