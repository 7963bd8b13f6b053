"""The missing-extra check: one line naming the extra to install, found without importing."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

from formats import toml
from formats.extras import EXTRAS, MissingExtraError, load_extra, missing, require

pytestmark = pytest.mark.vehicle

ROOT = Path(__file__).resolve().parents[1]


def _hide(monkeypatch: pytest.MonkeyPatch, *names: str) -> None:
    """Make find_spec report `names` as not installed and everything else as installed."""

    def find_spec(name: str, package: str | None = None) -> object | None:
        return None if name in names else object()

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)


def test_missing_module_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    _hide(monkeypatch, "pulp", "matplotlib")
    with pytest.raises(MissingExtraError) as info:
        require("compile", "turbo-curves build")
    message = str(info.value)
    # only what is missing, with the repository's pins (run here from the repository root)
    assert message == (
        "turbo-curves build needs the 'compile' extra (missing: pulp, matplotlib): "
        "pip install -c constraints.txt pulp matplotlib"
    )
    assert "\n" not in message
    assert isinstance(info.value, ImportError)


def test_the_hint_names_distributions_and_finds_the_pins_from_elsewhere(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    _hide(monkeypatch, "cv2", "PIL")
    monkeypatch.chdir(tmp_path)  # outside the repository: the pins' absolute path
    with pytest.raises(MissingExtraError) as info:
        require("profile", "turbo-profile")
    assert str(info.value).endswith(
        f"(missing: opencv-python-headless, pillow): pip install -c {ROOT / 'constraints.txt'} "
        "opencv-python-headless pillow"
    )


def test_a_package_that_fails_to_import_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    """As torch on a Jetson whose CUDA libraries are missing: OSError at import."""
    import importlib

    _hide(monkeypatch)
    real = importlib.import_module

    def broken(name: str, package: str | None = None) -> object:
        if name == "torch":
            raise OSError("libcudnn.so.9: cannot open shared object file: No such file")
        return real(name, package)

    monkeypatch.setattr(importlib, "import_module", broken)
    with pytest.raises(MissingExtraError) as info:
        load_extra("profile", "turbo-profile", ("numpy", "torch"))
    message = str(info.value)
    assert message.startswith(
        "turbo-profile needs torch, which is installed but fails to import (OSError: "
        "libcudnn.so.9: cannot open shared object file: No such file); a library it was "
        "built against is missing"
    )
    assert "\n" not in message


def test_installed_extra_passes(monkeypatch: pytest.MonkeyPatch) -> None:
    _hide(monkeypatch)
    require("eval", "turbo-eval")
    assert missing("profile") == ()


def test_unknown_extra_is_a_programming_error() -> None:
    with pytest.raises(ValueError, match="unknown extra 'gpu'"):
        missing("gpu")


def test_extras_match_pyproject() -> None:
    """Every extra the check knows is declared in pyproject.toml (and `all` covers them), and
    each distribution the hint names is one that extra declares."""
    declared = _optional_dependencies()
    assert set(EXTRAS) <= set(declared)
    assert declared["all"] == [f"turbo-toolkit[{','.join(EXTRAS)}]"]
    for extra, packages in EXTRAS.items():
        names = {re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0].lower() for r in declared[extra]}
        assert {dist for _, dist in packages} <= names, extra


def _optional_dependencies() -> dict[str, list[str]]:
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    return dict(toml.loads(text)["project"]["optional-dependencies"])


def test_a_command_without_its_extra_says_which_to_install(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """`turbo-curves build` and ILP allocations need `compile`, `turbo-profile` needs
    `profile`: one line, exit 2, nothing written."""
    from curves.cli import main as curves
    from profiler.cli import main as profile

    _hide(monkeypatch, "pulp", "torch")
    out = tmp_path / "b.curves.zip"
    assert (
        curves(["build", "--accuracy", "a.csv", "--config-table", "t.parquet", "-o", str(out)]) == 2
    )
    assert capsys.readouterr().err == (
        "turbo-curves: error: turbo-curves build needs the 'compile' extra (missing: pulp): "
        "pip install -c constraints.txt pulp\n"
    )
    with pytest.raises(SystemExit) as info:
        profile(["--out", str(tmp_path / "p.parquet")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs the 'profile' extra (missing: torch)" in err
    assert list(tmp_path.iterdir()) == []


def test_the_frontier_allocation_needs_no_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], reference_bundle_path: Path
) -> None:
    from curves.cli import main as curves

    _hide(monkeypatch, *(name for name, _ in EXTRAS["compile"]))
    argv = ["allocate", str(reference_bundle_path), "--bandwidth", "150", "--rtt", "20"]
    assert curves(argv) == 0
    assert curves([*argv, "--solver", "pulp"]) == 2
    assert "needs the 'compile' extra" in capsys.readouterr().err


def test_an_ilp_named_without_its_library_says_which_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], reference_bundle_path: Path
) -> None:
    """HiGHS needs only scipy (the `ilp` extra, for vehicles), CBC PuLP (`compile`): by the
    command, one line, exit 2; by the API, MissingExtraError before any model is built."""
    from curves.bundle import Bundle
    from curves.cli import main as curves

    _hide(monkeypatch, "scipy", "pulp")
    argv = ["allocate", str(reference_bundle_path), "--bandwidth", "150", "--rtt", "20"]
    assert curves([*argv, "--solver", "highs"]) == 2
    assert capsys.readouterr().err == (
        "turbo-curves: error: turbo-curves allocate needs the 'ilp' extra (missing: scipy): "
        "pip install -c constraints.txt scipy\n"
    )
    bundle = Bundle.load(reference_bundle_path)
    with pytest.raises(MissingExtraError, match=r"the highs ILP needs scipy: pip install"):
        bundle.allocate(150, 20, "highs")
