"""Loading detector weights: effdet `.pth` state dicts and the TURBO authors' Lightning `.ckpt`
files (built here from random-weight models), and every way a checkpoint can be wrong."""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import pytest
import torch

from models import create_model, get_model_config, load_catalog
from models.efficientdet import IMAGENET_MEAN, IMAGENET_STD
from models.efficientdet.checkpoints import (
    LIGHTNING_BENCH_PREFIX,
    LIGHTNING_NET_PREFIX,
    CheckpointError,
    CheckpointInfo,
    read_checkpoint,
)
from models.efficientdet.detector import Detector, load_checkpoint

D0 = "tf_efficientdet_d0"
SIZE = 128
SAMPLE_KEYS = (
    "backbone.conv_stem.weight",
    "fpn.cell.0.fnode.0.combine.edge_weights",
    "class_net.predict.conv_pw.weight",
    "class_net.predict.conv_pw.bias",
    "box_net.predict.conv_pw.bias",
)

State = dict[str, torch.Tensor]


def net_of(detector: Detector) -> torch.nn.Module:
    net = detector.bench.model
    assert isinstance(net, torch.nn.Module)
    return net


def net_state(detector: Detector) -> State:
    return {k: v.detach().clone() for k, v in net_of(detector).state_dict().items()}


def lightning_checkpoint(detector: Detector, **hparams: object) -> dict[str, object]:
    """The authors' layout: `self.model = DetBenchTrain(EfficientDet(config))` in Lightning."""
    state: dict[str, torch.Tensor] = {
        LIGHTNING_NET_PREFIX + k: v for k, v in net_state(detector).items()
    }
    state[LIGHTNING_BENCH_PREFIX + "anchors.boxes"] = dict(detector.bench.named_buffers())[
        "anchors.boxes"
    ].clone()
    return {
        "epoch": 3,
        "global_step": 1200,
        "pytorch-lightning_version": "2.2.0",
        "state_dict": state,
        "hyper_parameters": {"base_model": D0, "num_classes": 5, **hparams},
    }


def assert_same_weights(detector: Detector, saved: State) -> None:
    loaded = net_of(detector).state_dict()
    assert loaded.keys() == saved.keys()
    for key in SAMPLE_KEYS:
        assert torch.equal(loaded[key], saved[key]), key


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def d0_state() -> State:
    return net_state(create_model(D0, input_size=SIZE))


@pytest.fixture(scope="module")
def d0_5class() -> Detector:
    return create_model(D0, input_size=SIZE, num_classes=5)


@pytest.fixture(scope="module")
def files(
    tmp_path_factory: pytest.TempPathFactory, d0_state: State, d0_5class: Detector
) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("checkpoints")
    paths = {
        "pth": root / "d0.pth",
        "module": root / "d0-ddp.pth",
        "ckpt": root / "d0-waymo.ckpt",
    }
    torch.save(d0_state, paths["pth"])
    torch.save({"module." + k: v for k, v in d0_state.items()}, paths["module"])
    torch.save(lightning_checkpoint(d0_5class), paths["ckpt"])
    return paths


# --- effdet state dicts -------------------------------------------------------------------


def test_effdet_state_dict(files: dict[str, Path], d0_state: State) -> None:
    path = files["pth"]
    detector = create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert_same_weights(detector, d0_state)
    assert detector.checkpoint == CheckpointInfo(
        path=str(path),
        sha256=sha256(path),
        format="effdet-state-dict",
        num_classes=90,
        base_model=None,
        normalization=None,
    )
    assert detector.config.num_classes == 90
    assert detector.config.normalization == "imagenet"
    assert detector.config.norm_std == IMAGENET_STD


def test_module_prefix_is_stripped(files: dict[str, Path], d0_state: State) -> None:
    detector = create_model(D0, input_size=SIZE, checkpoint=str(files["module"]))
    assert_same_weights(detector, d0_state)
    assert detector.checkpoint is not None
    assert detector.checkpoint.format == "effdet-state-dict"
    assert detector.checkpoint.sha256 == sha256(files["module"])


@pytest.mark.parametrize("wrapper", ["state_dict", "model"])
def test_wrapped_state_dict(tmp_path: Path, d0_state: State, wrapper: str) -> None:
    path = tmp_path / "wrapped.pth"
    torch.save({wrapper: d0_state, "epoch": 7}, path)
    detector = create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert_same_weights(detector, d0_state)
    assert detector.checkpoint is not None
    assert detector.checkpoint.format == "effdet-state-dict"


def test_class_count_comes_from_the_head(tmp_path: Path, d0_5class: Detector) -> None:
    path = tmp_path / "d0-5.pth"
    saved = net_state(d0_5class)
    torch.save(saved, path)
    detector = create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert detector.checkpoint is not None
    assert detector.checkpoint.num_classes == 5
    assert detector.config.num_classes == 5
    assert_same_weights(detector, saved)


def test_read_checkpoint_returns_the_net_state(files: dict[str, Path], d0_state: State) -> None:
    state, info = read_checkpoint(files["module"])
    assert state.keys() == d0_state.keys()
    assert info.path == str(files["module"])


# --- the authors' Lightning checkpoints ---------------------------------------------------


def test_lightning_checkpoint(files: dict[str, Path], d0_5class: Detector) -> None:
    path = files["ckpt"]
    detector = create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert_same_weights(detector, net_state(d0_5class))
    assert detector.checkpoint == CheckpointInfo(
        path=str(path),
        sha256=sha256(path),
        format="lightning",
        num_classes=5,
        base_model=D0,
        normalization="mean-as-std",
    )
    assert detector.config.num_classes == 5
    assert detector.bench.model.class_net.predict.conv_pw.bias.numel() == 5 * 9
    # The authors trained dividing by the mean: that is what the checkpoint expects.
    assert detector.config.normalization == "mean-as-std"
    assert detector.config.norm_std == IMAGENET_MEAN
    with torch.no_grad():
        out = detector.bench(torch.zeros(1, 3, SIZE, SIZE))
    assert out.shape == (1, 100, 6)


def test_lightning_normalization_override(files: dict[str, Path]) -> None:
    detector = create_model(
        D0, input_size=SIZE, checkpoint=str(files["ckpt"]), normalization="imagenet"
    )
    assert detector.config.normalization == "imagenet"
    assert detector.config.norm_std == IMAGENET_STD
    assert detector.checkpoint is not None
    assert detector.checkpoint.normalization == "mean-as-std"  # what the file says


def test_catalog_normalization_reaches_the_model(tmp_path: Path, files: dict[str, Path]) -> None:
    catalog = tmp_path / "catalog.toml"
    catalog.write_text(
        "schema_version = 1\n"
        f'[models.v0]\narchitecture = "{D0}"\ninput_size = {SIZE}\nnormalization = "imagenet"\n'
        '[codecs.raw]\nformat = "raw"\n'
        '[tasks.detection]\nslo_ms = 150\nvehicle = ["v0"]\n'
        '[services.front]\ntask = "detection"\nwidth = 320\nheight = 240\n',
        encoding="utf-8",
    )
    ref = load_catalog(catalog).models["v0"]
    detector = create_model(ref.architecture, checkpoint=str(files["ckpt"]), **ref.overrides)
    assert detector.config.normalization == "imagenet"


def test_lightning_hparams_normalization(tmp_path: Path, d0_5class: Detector) -> None:
    path = tmp_path / "fixed.ckpt"
    torch.save(lightning_checkpoint(d0_5class, normalization="imagenet"), path)
    detector = create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert detector.checkpoint is not None
    assert detector.checkpoint.normalization == "imagenet"
    assert detector.config.normalization == "imagenet"


def test_lightning_without_hparams(tmp_path: Path, d0_5class: Detector) -> None:
    ckpt = lightning_checkpoint(d0_5class)
    del ckpt["hyper_parameters"]
    path = tmp_path / "bare.ckpt"
    torch.save(ckpt, path)
    _, info = read_checkpoint(path)
    assert (info.format, info.num_classes, info.base_model) == ("lightning", 5, None)
    assert info.normalization == "mean-as-std"


# --- bad checkpoints ----------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.pth"
    with pytest.raises(CheckpointError, match="does not exist") as err:
        create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert str(path) in str(err.value)


def test_random_bytes(tmp_path: Path) -> None:
    path = tmp_path / "noise.pth"
    path.write_bytes(bytes(range(256)) * 64)
    with pytest.raises(CheckpointError, match="cannot be read") as err:
        create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert str(path) in str(err.value)
    assert "\n" not in str(err.value)
    assert "Weights only load failed" not in str(err.value)  # the reason, not the preamble


def test_arbitrary_objects_are_not_unpickled(tmp_path: Path, d0_state: State) -> None:
    path = tmp_path / "pickled.pth"
    torch.save({"state_dict": d0_state, "args": argparse.Namespace(lr=0.1)}, path)
    with pytest.raises(CheckpointError, match="cannot be read") as err:
        read_checkpoint(path)
    assert "\n" not in str(err.value)
    # torch's message is many lines of advice around one useful line, with terminal escapes.
    assert str(err.value) == (
        f"checkpoint {path} cannot be read: Unsupported global: GLOBAL argparse.Namespace "
        "was not an allowed global by default"
    )
    assert "\x1b" not in str(err.value)


def test_not_a_dict(tmp_path: Path) -> None:
    path = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), path)
    with pytest.raises(CheckpointError, match="holds no state dict"):
        read_checkpoint(path)


def test_not_an_efficientdet(tmp_path: Path) -> None:
    path = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "fc.bias": torch.zeros(1000)}, path)
    with pytest.raises(CheckpointError, match="no EfficientDet class head") as err:
        create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert str(path) in str(err.value)


def test_missing_keys(tmp_path: Path, d0_state: State) -> None:
    path = tmp_path / "partial.pth"
    partial = {k: v for k, v in d0_state.items() if not k.startswith("box_net.")}
    torch.save(partial, path)
    with pytest.raises(ValueError, match=f"checkpoint {path} does not fit {D0}") as err:
        create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert "missing keys" in str(err.value)
    assert "box_net." in str(err.value)


def test_lightning_for_another_base_model(tmp_path: Path, d0_5class: Detector) -> None:
    path = tmp_path / "d4.ckpt"
    torch.save(lightning_checkpoint(d0_5class, base_model="tf_efficientdet_d4"), path)
    with pytest.raises(ValueError, match=f"is for tf_efficientdet_d4, not {D0}") as err:
        create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert str(path) in str(err.value)


def test_wrong_architecture(tmp_path: Path) -> None:
    path = tmp_path / "d1.pth"
    torch.save(net_state(create_model("tf_efficientdet_d1", input_size=SIZE)), path)
    with pytest.raises(ValueError, match=f"does not fit {D0}") as err:
        create_model(D0, input_size=SIZE, checkpoint=str(path))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "case",
    [pytest.param(case) for case in ("missing keys", "another base_model")],
)
def test_fit_errors_are_checkpoint_errors(
    tmp_path: Path, d0_state: State, d0_5class: Detector, case: str
) -> None:
    path = tmp_path / "bad.ckpt"
    if case == "missing keys":
        torch.save({k: v for k, v in d0_state.items() if not k.startswith("box_net.")}, path)
    else:
        torch.save(lightning_checkpoint(d0_5class, base_model="tf_efficientdet_d4"), path)
    with pytest.raises(CheckpointError):
        create_model(D0, input_size=SIZE, checkpoint=str(path))


def test_a_fixed_class_count_must_match(files: dict[str, Path], d0_5class: Detector) -> None:
    """A catalog's `num_classes` is fixed: weights with another head are refused."""
    with pytest.raises(CheckpointError, match="has 90 classes") as err:
        create_model(
            D0, input_size=SIZE, checkpoint=str(files["pth"]), num_classes=5, fixed_num_classes=True
        )
    assert str(files["pth"]) in str(err.value)
    assert "num_classes = 5" in str(err.value)
    detector = create_model(
        D0, input_size=SIZE, checkpoint=str(files["ckpt"]), num_classes=5, fixed_num_classes=True
    )
    assert detector.config.num_classes == 5
    assert_same_weights(detector, net_state(d0_5class))
    # Not fixed: the checkpoint's own count wins, as before.
    free = create_model(D0, input_size=SIZE, checkpoint=str(files["pth"]), num_classes=5)
    assert free.config.num_classes == 90


def test_load_checkpoint_is_the_check_build_uses(files: dict[str, Path], d0_state: State) -> None:
    """`turbo-profile` checks every --checkpoint with this before measuring anything."""
    config = get_model_config(D0, input_size=SIZE)
    net, resolved, info = load_checkpoint(config, files["module"])
    assert info.sha256 == sha256(files["module"])
    assert resolved.normalization == "imagenet" and resolved.num_classes == 90
    assert net.state_dict().keys() == d0_state.keys()
    with pytest.raises(CheckpointError, match="does not fit"):
        load_checkpoint(get_model_config("tf_efficientdet_d1", input_size=SIZE), files["pth"])


def test_unknown_normalization_in_hparams(tmp_path: Path, d0_5class: Detector) -> None:
    path = tmp_path / "odd.ckpt"
    torch.save(lightning_checkpoint(d0_5class, normalization="zscore"), path)
    with pytest.raises(ValueError, match="normalization 'zscore'"):
        create_model(D0, input_size=SIZE, checkpoint=str(path))
