"""The configuration catalog: the default TURBO detection space, selection, and bad catalogs."""

from __future__ import annotations

import hashlib
import itertools
import re
from pathlib import Path
from typing import Any

import pytest

from models import registry
from models.catalog import (
    Catalog,
    CatalogError,
    Codec,
    default_catalog_path,
    load_catalog,
)

CLOUD_MODELS = ("ed2", "ed4", "ed6", "ed7x")
PLACEMENTS = ("image", "input")
CODECS = ("raw", "png", "jpeg95", "jpeg90", "jpeg75", "jpeg50")
EXPECTED_IDS = {"ed1-vehicle"} | {
    f"{m}-{p}-{c}" for m, p, c in itertools.product(CLOUD_MODELS, PLACEMENTS, CODECS)
}
SERVICES = {
    "front": (1920, 1280),
    "front_left": (1920, 1280),
    "front_right": (1920, 1280),
    "side_left": (1920, 886),
    "side_right": (1920, 886),
}


@pytest.fixture(scope="module")
def default() -> Catalog:
    return load_catalog()


# --- the default catalog ------------------------------------------------------------------


MOTION_IDS = ["motioncnn-vehicle", "mtr-tracks-raw", "mtr-tracks-float16", "mtr-tracks-zstd"]


def test_default_services(default: Catalog) -> None:
    assert list(default.services) == [*SERVICES, "motion"]
    for name, (width, height) in SERVICES.items():
        service = default.services[name]
        assert service.name == name
        assert service.declared == {"width": width, "height": height}
        assert service.family == "detection"
        assert service.task == "detection"
        assert service.slo_ms == 150.0


def test_default_motion_service(default: Catalog) -> None:
    motion = default.services["motion"]
    assert (motion.family, motion.task, motion.slo_ms) == ("motion", "motion", 250.0)
    assert motion.declared == {"max_agents": 128, "centre_agents": 8}
    assert [c.id for c in motion.configurations] == MOTION_IDS
    assert {c.placement for c in motion.configurations[1:]} == {"tracks"}
    assert default.models["motioncnn"].family == default.models["mtr"].family == "motion"


def test_default_configurations_are_the_49_turbo_ids(default: Catalog) -> None:
    assert len(EXPECTED_IDS) == 49
    for service in (default.services[name] for name in SERVICES):
        ids = [c.id for c in service.configurations]
        assert len(ids) == 49
        assert len(set(ids)) == 49
        assert set(ids) == EXPECTED_IDS
        assert ids[0] == "ed1-vehicle"


def test_default_configuration_fields(default: Catalog) -> None:
    configs = {c.id: c for c in default.services["front"].configurations}
    vehicle = configs["ed1-vehicle"]
    assert (vehicle.model, vehicle.side, vehicle.placement, vehicle.codec) == (
        "ed1",
        "vehicle",
        None,
        None,
    )
    assert vehicle.task == "detection"
    cloud = configs["ed4-input-jpeg50"]
    assert (cloud.model, cloud.side, cloud.placement, cloud.codec) == (
        "ed4",
        "cloud",
        "input",
        "jpeg50",
    )
    # The two uncompressed variants of a model are distinct (the authors' naming is not).
    assert configs["ed2-image-raw"] != configs["ed2-input-raw"]
    assert configs["ed2-image-raw"].placement == "image"
    assert configs["ed2-input-raw"].placement == "input"
    for config in configs.values():
        assert config.side in ("vehicle", "cloud")
        if config.side == "cloud":
            assert config.id == f"{config.model}-{config.placement}-{config.codec}"


def test_default_models_and_codecs(default: Catalog) -> None:
    detectors = {k: m for k, m in default.models.items() if m.family == "efficientdet"}
    archs = {k: m.architecture for k, m in default.models.items()}
    assert archs == {
        "motioncnn": "motioncnn-xception71",
        "mtr": "mtr-waymo",
        "ed1": "tf_efficientdet_d1",
        "ed2": "tf_efficientdet_d2",
        "ed4": "tf_efficientdet_d4",
        "ed6": "tf_efficientdet_d6",
        "ed7x": "tf_efficientdet_d7x",
    }
    sizes = {
        k: registry.get_model_config(m.architecture, **m.overrides).input_size
        for k, m in detectors.items()
    }
    assert sizes == {"ed1": 640, "ed2": 768, "ed4": 1024, "ed6": 1280, "ed7x": 1536}
    assert all(m.options == {"num_classes": 5} for m in detectors.values())
    # The TURBO authors' models detect 5 classes (shared/reference/README.md), not COCO's 90.
    assert len(detectors) == 5
    assert default.codecs["zstd"] == Codec("zstd", "zstd")
    assert default.codecs["float16"] == Codec("float16", "float16")
    assert default.codecs["raw"] == Codec("raw", "raw")
    # PNG keeps cv2's defaults: no level.
    assert default.codecs["png"] == Codec("png", "png", quality=None, level=None)
    for q in (95, 90, 75, 50):
        assert default.codecs[f"jpeg{q}"] == Codec(f"jpeg{q}", "jpeg", quality=q)
    assert default.codecs["raw"].format == "raw"
    assert default.codecs["png"].format == "png"
    assert default.codecs["jpeg95"].format == "jpeg"


def test_default_catalog_path_and_digest(default: Catalog) -> None:
    path = default_catalog_path()
    assert path.name == "default_catalog.toml"
    assert default.path == str(path)
    assert default.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert load_catalog(path).sha256 == default.sha256


# --- select -------------------------------------------------------------------------------


def test_select_everything(default: Catalog) -> None:
    pairs = default.select()
    assert len(pairs) == 5 * 49 + len(MOTION_IDS)
    assert [s.name for s, _ in pairs[::49]] == [*SERVICES, "motion"]
    assert len({(s.name, c.id) for s, c in pairs}) == 5 * 49 + len(MOTION_IDS)


def test_select_services(default: Catalog) -> None:
    pairs = default.select(["side_left", "front"])
    assert len(pairs) == 2 * 49
    # The order of the request is kept.
    assert pairs[0][0].name == "side_left"
    assert pairs[-1][0].name == "front"


@pytest.mark.parametrize(
    ("glob", "per_service"),
    [
        ("ed2-*", 12),  # 2 placements x 6 codecs
        ("ed1-*", 1),
        ("ed1-vehicle", 1),
        ("*-input-*", 24),
        ("*-jpeg*", 32),  # 4 models x 2 placements x 4 qualities
        ("ed7x-image-png", 1),
        ("*", 49),
    ],
)
def test_select_glob(default: Catalog, glob: str, per_service: int) -> None:
    pairs = default.select(list(SERVICES), configs=glob)
    assert len(pairs) == 5 * per_service
    one = default.select(["front"], glob)
    assert len(one) == per_service
    assert all(s.name == "front" for s, _ in one)


def test_select_glob_is_case_sensitive(default: Catalog) -> None:
    with pytest.raises(CatalogError):
        default.select(configs="ED2-*")


def test_select_unknown_service(default: Catalog) -> None:
    with pytest.raises(CatalogError, match="unknown service rear") as err:
        default.select(["front", "rear"])
    assert "front_left" in str(err.value)  # lists the known services


def test_select_a_service_named_twice(default: Catalog) -> None:
    with pytest.raises(CatalogError, match="service front named twice"):
        default.select(["front", "side_left", "front"])


def test_select_glob_matching_nothing(default: Catalog) -> None:
    with pytest.raises(CatalogError, match=r"'ed3-\*' matches no configuration"):
        default.select(configs="ed3-*")
    with pytest.raises(CatalogError, match="matches no configuration"):
        default.select(["side_right"], "ed1-image-*")


def test_select_takes_comma_separated_globs(default: Catalog) -> None:
    """As --services takes names (issue 22: 'ed1-*,ed2-image-jpeg90' matched nothing)."""
    pairs = default.select(["front", "side_left"], "ed1-*, ed2-image-jpeg90")
    assert [(s.name, c.id) for s, c in pairs] == [
        ("front", "ed1-vehicle"),
        ("front", "ed2-image-jpeg90"),
        ("side_left", "ed1-vehicle"),
        ("side_left", "ed2-image-jpeg90"),
    ]
    assert len(default.select(["front"], "ed1-*,ed1-vehicle")) == 1  # overlaps count once


def test_a_pattern_matching_nothing_names_the_closest_ids(default: Catalog) -> None:
    with pytest.raises(CatalogError) as err:
        default.select(["front"], "ed1-*,ed2-jpeg90")  # the placement left out
    message = str(err.value)
    assert message.startswith("configuration glob 'ed2-jpeg90' matches no configuration")
    assert "closest: ed2-input-jpeg90, ed2-image-jpeg90" in message
    assert "turbo-profile --list-configs lists them" in message
    with pytest.raises(CatalogError, match="ids look like ed1-vehicle, ed2-image-raw"):
        default.select(["front"], "zz*")
    with pytest.raises(CatalogError, match="an empty pattern"):
        default.select(["front"], "ed1-*,")


# --- small catalogs -----------------------------------------------------------------------

BASE = """\
schema_version = 1

[models.ed1]
architecture = "tf_efficientdet_d1"

[models.ed2]
architecture = "tf_efficientdet_d2"
input_size = 256

[codecs.raw]
format = "raw"

[codecs.png]
format = "png"

[codecs.jpeg90]
format = "jpeg"
quality = 90

[tasks.detection]
slo_ms = 150
vehicle = ["ed1"]
cloud = ["ed2"]
placements = ["image", "input"]
codecs = ["raw", "png", "jpeg90"]

[services.front]
task = "detection"
width = 1920
height = 1280
"""


def write(tmp_path: Path, text: str, name: str = "catalog.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def edited(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def test_small_catalog(tmp_path: Path) -> None:
    cat = load_catalog(write(tmp_path, BASE))
    assert [c.id for c in cat.services["front"].configurations] == [
        "ed1-vehicle",
        "ed2-image-raw",
        "ed2-image-png",
        "ed2-image-jpeg90",
        "ed2-input-raw",
        "ed2-input-png",
        "ed2-input-jpeg90",
    ]
    assert cat.models["ed2"].options == {"input_size": 256}
    assert cat.models["ed1"].overrides["input_size"] is None
    assert cat.path == str(tmp_path / "catalog.toml")
    assert cat.sha256 == hashlib.sha256(BASE.encode()).hexdigest()


def test_string_path_is_accepted(tmp_path: Path) -> None:
    assert load_catalog(str(write(tmp_path, BASE))).services["front"].declared["width"] == 1920


def test_service_slo_overrides_task(tmp_path: Path) -> None:
    text = edited("height = 1280\n", "height = 1280\nslo_ms = 90.5\n")
    assert load_catalog(write(tmp_path, text)).services["front"].slo_ms == 90.5


def test_vehicle_only_task(tmp_path: Path) -> None:
    text = edited('cloud = ["ed2"]\n', "")
    ids = [c.id for c in load_catalog(write(tmp_path, text)).services["front"].configurations]
    assert ids == ["ed1-vehicle"]


def test_num_classes(tmp_path: Path) -> None:
    text = edited("input_size = 256\n", "input_size = 256\nnum_classes = 5\n")
    cat = load_catalog(write(tmp_path, text))
    assert cat.models["ed2"].options == {"input_size": 256, "num_classes": 5}
    assert cat.models["ed1"].options == {}
    assert cat.models["ed2"].overrides == {
        "input_size": 256,
        "normalization": None,
        "num_classes": 5,
        "fixed_num_classes": True,
    }
    built = registry.get_model_config("tf_efficientdet_d2", **cat.models["ed2"].overrides)
    assert (built.num_classes, built.fixed_num_classes) == (5, True)
    default = registry.get_model_config("tf_efficientdet_d1", **cat.models["ed1"].overrides)
    assert (default.num_classes, default.fixed_num_classes) == (90, False)


def test_png_level_and_normalization(tmp_path: Path) -> None:
    text = edited('format = "png"\n', 'format = "png"\nlevel = 9\n')
    text = edited("input_size = 256\n", 'input_size = 256\nnormalization = "imagenet"\n', text)
    cat = load_catalog(write(tmp_path, text))
    assert cat.codecs["png"].level == 9
    assert cat.models["ed2"].options["normalization"] == "imagenet"


def test_digest_follows_content(tmp_path: Path) -> None:
    a = load_catalog(write(tmp_path, BASE, "a.toml"))
    b = load_catalog(write(tmp_path, BASE + "\n# a comment\n", "b.toml"))
    assert a.sha256 != b.sha256


MOTION = (
    BASE
    + """
[codecs.zstd]
format = "zstd"

[models.motioncnn]
architecture = "motioncnn-xception71"

[models.mtr]
architecture = "mtr-waymo"

[tasks.motion]
vehicle = ["motioncnn"]
cloud = ["mtr"]
placements = ["tracks"]
codecs = ["raw", "zstd"]

[services.motion]
task = "motion"
max_agents = 64
"""
)
"""BASE with a motion task and service."""


def test_motion_ids_fit_the_scheme(tmp_path: Path) -> None:
    """The motion families give `motioncnn-vehicle` and `mtr-tracks-raw` in the same scheme;
    a motion service declares its scene limits, not a frame size."""
    cat = load_catalog(write(tmp_path, MOTION))
    ids = [c.id for c in cat.services["motion"].configurations]
    assert ids == ["motioncnn-vehicle", "mtr-tracks-raw", "mtr-tracks-zstd"]
    assert cat.services["motion"].declared == {"max_agents": 64, "centre_agents": 8}
    assert cat.models["mtr"].options == {}
    assert len(cat.services["front"].configurations) == 7


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('placements = ["tracks"]', 'placements = ["image"]', "unknown placement 'image'"),
        ('codecs = ["raw", "zstd"]', 'codecs = ["png"]', "codec 'png' (png) does not suit motion"),
        ("max_agents = 64", "max_agents = 129", "max_agents must be an integer in 1..128"),
    ],
)
def test_motion_family_refuses_what_it_does_not_know(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    with pytest.raises(CatalogError, match=re.escape(message)):
        load_catalog(write(tmp_path, MOTION.replace(old, new)))


# --- bad catalogs -------------------------------------------------------------------------

BAD: list[tuple[str, str, str, tuple[str, ...]]] = [
    # (case, old, new, substrings the message must contain besides the file name)
    (
        "unknown architecture",
        'architecture = "tf_efficientdet_d2"',
        'architecture = "tf_efficientdet_d99"',
        ("model 'ed2'", "unknown architecture 'tf_efficientdet_d99'"),
    ),
    (
        "missing architecture",
        'architecture = "tf_efficientdet_d2"\n',
        "",
        ("model 'ed2'", "needs an architecture"),
    ),
    (
        "small input size",
        "input_size = 256",
        "input_size = 16",
        ("model 'ed2'", "input_size"),
    ),
    (
        "unknown codec format",
        'format = "png"',
        'format = "webp"',
        ("codec 'png'", "unknown format 'webp'"),
    ),
    ("JPEG quality 0", "quality = 90", "quality = 0", ("codec 'jpeg90'", "quality 0", "1-100")),
    (
        "JPEG quality 101",
        "quality = 90",
        "quality = 101",
        ("codec 'jpeg90'", "quality 101", "1-100"),
    ),
    (
        "JPEG quality missing",
        "quality = 90\n",
        "",
        ("codec 'jpeg90'", "JPEG quality None"),
    ),
    (
        "JPEG quality not an integer",
        "quality = 90",
        'quality = "90"',
        ("codec 'jpeg90'", "JPEG quality '90'"),
    ),
    (
        "PNG level 10",
        'format = "png"\n',
        'format = "png"\nlevel = 10\n',
        ("codec 'png'", "level 10", "0-9"),
    ),
    (
        "PNG level -1",
        'format = "png"\n',
        'format = "png"\nlevel = -1\n',
        ("codec 'png'", "level -1"),
    ),
    (
        "level on a JPEG codec",
        "quality = 90\n",
        "quality = 90\nlevel = 3\n",
        ("codec 'jpeg90'", "level 3", "png"),
    ),
    (
        "unknown placement",
        'placements = ["image", "input"]',
        'placements = ["image", "lidar"]',
        ("task 'detection'", "unknown placement 'lidar'"),
    ),
    (
        "task without a vehicle model",
        'vehicle = ["ed1"]\n',
        "",
        ("task 'detection'", "vehicle model"),
    ),
    (
        "a vehicle list holding a list (found by the fuzzer: a TypeError before)",
        'vehicle = ["ed1"]\n',
        "vehicle = [[]]\n",
        ("task 'detection'", "names unknown entry []"),
    ),
    (
        "task with an empty vehicle list",
        'vehicle = ["ed1"]',
        "vehicle = []",
        ("task 'detection'", "vehicle model"),
    ),
    (
        "task naming an unknown cloud model",
        'cloud = ["ed2"]',
        'cloud = ["ed2", "ed9"]',
        ("task 'detection'", "cloud", "'ed9'"),
    ),
    (
        "task naming an unknown vehicle model",
        'vehicle = ["ed1"]',
        'vehicle = ["ed0"]',
        ("task 'detection'", "vehicle", "'ed0'"),
    ),
    (
        "task naming an unknown codec",
        'codecs = ["raw", "png", "jpeg90"]',
        'codecs = ["raw", "jpeg80"]',
        ("task 'detection'", "codecs", "'jpeg80'"),
    ),
    (
        "task list that is not a list",
        'vehicle = ["ed1"]',
        'vehicle = "ed1"',
        ("task 'detection'", "vehicle must be a list"),
    ),
    (
        "service with an unknown task",
        'task = "detection"',
        'task = "tracking"',
        ("service 'front'", "unknown task 'tracking'"),
    ),
    (
        "service without a task",
        'task = "detection"\n',
        "",
        ("service 'front'", "unknown task"),
    ),
    ("zero SLO", "slo_ms = 150", "slo_ms = 0", ("service 'front'", "SLO must be positive")),
    ("negative SLO", "slo_ms = 150", "slo_ms = -5", ("service 'front'", "SLO must be positive")),
    ("NaN SLO", "slo_ms = 150", "slo_ms = nan", ("service 'front'", "positive and finite")),
    ("infinite SLO", "slo_ms = 150", "slo_ms = inf", ("service 'front'", "positive and finite")),
    (
        "TOML nested deeper than 64",
        "slo_ms = 150",
        "slo_ms = 150\nx = " + "[" * 100_000 + "]" * 100_000,
        ("nested deeper than 64",),
    ),
    (
        "negative service SLO",
        "height = 1280\n",
        "height = 1280\nslo_ms = -1\n",
        ("service 'front'", "SLO must be positive"),
    ),
    ("missing width", "width = 1920\n", "", ("service 'front'", "width")),
    ("zero height", "height = 1280", "height = 0", ("service 'front'", "height")),
    ("width not an integer", "width = 1920", 'width = "1920"', ("service 'front'", "width")),
    ("wrong schema_version", "schema_version = 1", "schema_version = 2", ("schema_version 2",)),
    ("missing schema_version", "schema_version = 1\n", "", ("schema_version None",)),
    (
        "no services",
        '[services.front]\ntask = "detection"\nwidth = 1920\nheight = 1280\n',
        "",
        ("[services]",),
    ),
    (
        "task naming a removed codec",
        '[codecs.raw]\nformat = "raw"\n',
        "",
        ("task 'detection'", "'raw'"),
    ),
    ("bad TOML", "[tasks.detection]", "[tasks.detection", ("not valid TOML",)),
    # typos: a key no table knows is an error, not silently ignored
    (
        "unknown model key",
        "input_size = 256",
        "input_size = 256\ninput_sise = 512",
        ("model 'ed2'", "unknown key 'input_sise'", "num_classes"),
    ),
    (
        "unknown codec key",
        "quality = 90",
        "quality = 90\nqualty = 80",
        ("codec 'jpeg90'", "unknown key 'qualty'"),
    ),
    (
        "unknown task key",
        'placements = ["image", "input"]',
        'placement = ["image", "input"]',
        ("task 'detection'", "unknown key 'placement'"),
    ),
    (
        "unknown service key",
        "width = 1920",
        "widht = 1920",
        ("service 'front'", "unknown key 'widht'"),
    ),
    (
        "unknown top-level key",
        "schema_version = 1\n",
        "schema_version = 1\nversion = 2\n",
        ("top level", "unknown key 'version'"),
    ),
    # booleans are not integers
    (
        "boolean schema_version",
        "schema_version = 1",
        "schema_version = true",
        ("schema_version True",),
    ),
    ("boolean JPEG quality", "quality = 90", "quality = true", ("codec 'jpeg90'", "quality True")),
    (
        "boolean PNG level",
        'format = "png"\n',
        'format = "png"\nlevel = true\n',
        ("codec 'png'", "level True"),
    ),
    ("boolean width", "width = 1920", "width = true", ("service 'front'", "width")),
    ("boolean height", "height = 1280", "height = true", ("service 'front'", "height")),
    ("boolean input_size", "input_size = 256", "input_size = true", ("model 'ed2'", "input_size")),
    (
        "boolean num_classes",
        "input_size = 256",
        "input_size = 256\nnum_classes = true",
        ("model 'ed2'", "num_classes must be a positive integer"),
    ),
    (
        "zero num_classes",
        "input_size = 256",
        "input_size = 256\nnum_classes = 0",
        ("model 'ed2'", "num_classes must be a positive integer"),
    ),
    (
        "fractional num_classes",
        "input_size = 256",
        "input_size = 256\nnum_classes = 5.0",
        ("model 'ed2'", "num_classes must be a positive integer"),
    ),
    (
        "string num_classes",
        "input_size = 256",
        'input_size = 256\nnum_classes = "5"',
        ("model 'ed2'", "num_classes must be a positive integer"),
    ),
    # table keys become parts of configuration IDs
    ("upper-case model key", "[models.ed2]", "[models.ED2]", ("model 'ED2'", "^[a-z0-9_]+$")),
    (
        "codec key with a dash",
        "[codecs.jpeg90]",
        "[codecs.jpeg-90]",
        ("codec 'jpeg-90'", "^[a-z0-9_]+$"),
    ),
    (
        "service key with a dash",
        "[services.front]",
        "[services.front-left]",
        ("service 'front-left'", "^[a-z0-9_]+$"),
    ),
    ("task key with a space", "[tasks.detection]", '[tasks."de tection"]', ("task 'de tection'",)),
]


@pytest.mark.parametrize(("old", "new", "expected"), [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_catalog(tmp_path: Path, old: str, new: str, expected: tuple[str, ...]) -> None:
    path = write(tmp_path, edited(old, new))
    with pytest.raises(CatalogError) as err:
        load_catalog(path)
    message = str(err.value)
    assert message.startswith(f"catalog {path}: ")
    assert "\n" not in message
    for part in expected:
        assert part in message


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(CatalogError, match="cannot read") as err:
        load_catalog(path)
    assert str(path) in str(err.value)


def test_directory_is_not_a_catalog(tmp_path: Path) -> None:
    with pytest.raises(CatalogError, match="cannot read"):
        load_catalog(tmp_path)


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"schema_version = 1\n# caf\xe9\n")
    with pytest.raises(CatalogError, match="not valid TOML") as err:
        load_catalog(path)
    assert str(path) in str(err.value)


def test_catalog_error_is_a_value_error() -> None:
    assert issubclass(CatalogError, ValueError)


# Known gaps in models/catalog.py (see the report): strict, so a fix shows up as XPASS.
MALFORMED: list[tuple[str, str, str, Any]] = [
    (
        "duplicate configuration ids",
        'vehicle = ["ed1"]',
        'vehicle = ["ed1", "ed1"]',
        "duplicate list entries give duplicate configuration IDs, accepted silently",
    ),
    (
        "non-numeric SLO",
        "slo_ms = 150",
        'slo_ms = "fast"',
        "float() raises a plain ValueError without the file or entry",
    ),
    (
        "entry that is not a table",
        '[models.ed1]\narchitecture = "tf_efficientdet_d1"\n',
        'models.ed1 = "tf_efficientdet_d1"\n',
        "entry.get on a str raises AttributeError",
    ),
    (
        "placements that is not a list",
        'placements = ["image", "input"]',
        'placements = "image"',
        "a string is iterated per character: \"unknown placement 'i'\"",
    ),
]


@pytest.mark.parametrize(
    ("old", "new"),
    [pytest.param(g[1], g[2]) for g in MALFORMED],
    ids=[g[0] for g in MALFORMED],
)
def test_malformed_entries_are_catalog_errors(tmp_path: Path, old: str, new: str) -> None:
    path = write(tmp_path, edited(old, new))
    with pytest.raises(CatalogError) as err:
        load_catalog(path)
    message = str(err.value)
    assert message.startswith(f"catalog {path}: ")
    assert "unknown placement 'i'" not in message
