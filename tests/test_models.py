"""The model registry and the EfficientDet family: names, configs, overrides, one forward pass."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import effdet
import pytest
import torch
from effdet.config.model_config import efficientdet_model_param_dict

from models import create_model, get_model_config, list_models, register_model
from models.efficientdet import IMAGENET_MEAN, IMAGENET_STD, NORMALIZATIONS, DetectorConfig
from models.efficientdet.detector import Detector
from models.registry import UnknownModelError

D_VARIANTS = [f"tf_efficientdet_d{i}" for i in range(8)] + ["tf_efficientdet_d7x"]


# --- registry -----------------------------------------------------------------------------


def test_list_models_glob() -> None:
    names = list_models("tf_efficientdet_d*")
    assert set(D_VARIANTS) <= set(names)
    assert names == sorted(names)
    assert all(n.startswith("tf_efficientdet_d") for n in names)
    assert set(names) <= set(list_models())
    assert list_models("no_such_model*") == []
    assert list_models("tf_efficientdet_d7x") == ["tf_efficientdet_d7x"]


@pytest.mark.parametrize("name", D_VARIANTS)
def test_input_sizes_come_from_effdet(name: str) -> None:
    config = get_model_config(name)
    assert config.input_size == efficientdet_model_param_dict[name]["image_size"][0]
    assert (config.input_size, config.input_size) == tuple(
        effdet.get_efficientdet_config(name).image_size
    )


def test_detector_defaults() -> None:
    config = get_model_config("tf_efficientdet_d4")
    assert isinstance(config, DetectorConfig)
    assert config.name == "tf_efficientdet_d4"
    assert config.family == "efficientdet"
    assert config.num_classes == 90
    assert config.mean == IMAGENET_MEAN
    assert config.std == IMAGENET_STD
    assert config.interpolation == "bilinear"
    assert config.normalization is None  # resolved when built
    assert config.fill_color == (124, 116, 104)


def test_fill_colour_for_every_variant() -> None:
    for name in list_models("tf_efficientdet_*"):
        assert get_model_config(name).fill_color == (124, 116, 104)


def test_norm_std_follows_normalization() -> None:
    config = get_model_config("tf_efficientdet_d0")
    assert config.norm_std == IMAGENET_STD
    assert get_model_config("tf_efficientdet_d0", normalization="imagenet").norm_std == (
        IMAGENET_STD
    )
    assert get_model_config("tf_efficientdet_d0", normalization="mean-as-std").norm_std == (
        IMAGENET_MEAN
    )
    assert set(NORMALIZATIONS) == {"imagenet", "mean-as-std"}


def test_unknown_model() -> None:
    with pytest.raises(UnknownModelError, match="unknown model 'tf_efficientdet_d9'") as err:
        get_model_config("tf_efficientdet_d9")
    assert isinstance(err.value, KeyError)
    assert "tf_efficientdet_d0" in str(err.value)  # lists the known names
    assert "\n" not in str(err.value)
    with pytest.raises(UnknownModelError):
        create_model("resnet50")


def test_overrides_apply() -> None:
    base = get_model_config("tf_efficientdet_d0")
    config = get_model_config("tf_efficientdet_d0", input_size=256, num_classes=5)
    assert (config.input_size, config.num_classes) == (256, 5)
    assert config.name == "tf_efficientdet_d0"
    # The registered default is untouched.
    assert (base.input_size, base.num_classes) == (512, 90)
    assert get_model_config("tf_efficientdet_d0") == base


def test_none_overrides_are_ignored() -> None:
    base = get_model_config("tf_efficientdet_d1")
    assert get_model_config("tf_efficientdet_d1", input_size=None, normalization=None) is base


def test_unknown_override_field() -> None:
    with pytest.raises(TypeError):
        get_model_config("tf_efficientdet_d0", depth=3)


@dataclass(frozen=True)
class _ToyConfig:
    name: str
    width: int = 4
    family: str = "toy"


def test_register_and_create(isolated_registry: dict[str, Any]) -> None:
    calls: list[tuple[Any, str | None]] = []

    def build(config: _ToyConfig, *, checkpoint: str | None = None) -> str:
        calls.append((config, checkpoint))
        return f"toy{config.width}"

    register_model(_ToyConfig("toy_a"), build)
    assert list_models("toy_*") == ["toy_a"]
    assert create_model("toy_a", width=8, checkpoint="w.pth") == "toy8"
    assert calls == [(_ToyConfig("toy_a", width=8), "w.pth")]
    assert create_model("toy_a") == "toy4"
    assert calls[-1] == (_ToyConfig("toy_a"), None)


def test_register_twice(isolated_registry: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="already registered"):
        register_model(DetectorConfig(name="tf_efficientdet_d0", input_size=512), lambda c: c)


def test_isolated_registry_does_not_leak() -> None:
    assert list_models("toy_*") == []


# --- building and running -----------------------------------------------------------------


@pytest.fixture(scope="module")
def d0() -> Detector:
    detector = create_model("tf_efficientdet_d0", input_size=128)
    assert isinstance(detector, Detector)
    return detector


def test_built_detector(d0: Detector) -> None:
    assert isinstance(d0.bench, effdet.DetBenchPredict)
    assert not d0.bench.training
    assert d0.checkpoint is None
    assert d0.config.input_size == 128
    assert d0.config.normalization == "imagenet"  # no checkpoint: the true std
    assert d0.config.norm_std == IMAGENET_STD
    net = d0.bench.model
    assert tuple(net.config.image_size) == (128, 128)
    assert net.config.num_classes == 90
    assert net.class_net.predict.conv_pw.bias.numel() == 90 * 9


def test_forward_pass(d0: Detector) -> None:
    with torch.no_grad():
        out = d0.bench(torch.zeros(1, 3, 128, 128))
    # (batch, max detections, [x0, y0, x1, y1, score, class])
    assert out.shape == (1, 100, 6)
    assert torch.isfinite(out).all()


def test_num_classes_override_builds_that_head() -> None:
    detector = create_model("tf_efficientdet_d0", input_size=128, num_classes=5)
    assert detector.config.num_classes == 5
    assert detector.bench.model.class_net.predict.conv_pw.bias.numel() == 5 * 9


def test_random_weights_differ_between_builds(d0: Detector) -> None:
    other = create_model("tf_efficientdet_d0", input_size=128)
    key = "model.class_net.conv_rep.0.conv_dw.weight"
    assert not torch.equal(d0.bench.state_dict()[key], other.bench.state_dict()[key])


def test_unknown_normalization() -> None:
    with pytest.raises(ValueError, match="normalization 'zscore'"):
        create_model("tf_efficientdet_d0", input_size=128, normalization="zscore")


def test_the_variant_table_is_effdets() -> None:
    """The family registers without importing effdet: its table must match effdet's own."""
    from models.efficientdet.variants import INPUT_SIZES

    assert {
        name: int(params.get("image_size", (512, 512))[0])
        for name, params in efficientdet_model_param_dict.items()
    } == INPUT_SIZES
