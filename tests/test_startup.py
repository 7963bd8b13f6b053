"""Bad input is refused before the heavy imports: each command run in a fresh interpreter,
then which of torch, OpenCV and the model code it had imported by exit (no timing here;
benchmarks/test_bench_startup.py times the same paths from process start to exit)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from profiler.device import nvidia_trace

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "tests" / "data" / "tiny_catalog.toml")
MEASURING = ("torch", "torchvision", "cv2", "effdet", "timm", "scipy", "pipelines")
"""What measuring needs and refusing must not: the ML stack, and scipy (1 s of imports)."""

PROBE = """
import json, sys
from {module} import main
try:
    code = main({argv!r})
except SystemExit as exc:
    code = exc.code
loaded = sorted(m for m in {watched!r} if m in sys.modules)
with open({report!r}, "w") as out:
    json.dump({{"code": code, "loaded": loaded}}, out)
"""


def _probe(tmp_path: Path, module: str, *argv: str) -> tuple[int, list[str], str]:
    """(exit code, watched modules imported by exit, stderr) of `module`'s main(argv)."""
    report = tmp_path / "report.json"
    code = PROBE.format(module=module, argv=list(argv), watched=MEASURING, report=str(report))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(report.read_text())
    return result["code"], result["loaded"], done.stderr


NO_GPU = pytest.mark.skipif(nvidia_trace() is not None, reason="this machine has an NVIDIA GPU")


@pytest.mark.parametrize(
    "argv",
    [
        ("--services", "nosuch"),
        ("--configs", "ed1-*,nothing-*"),
        ("--samples", "0"),
        ("--samples", "many"),  # argparse
        ("--frames", "/nonexistent/frames"),
        ("--scenes", "/nonexistent/scenes"),
        ("--checkpoint", "ed4=/nonexistent.pth"),
        ("--catalog", "/nonexistent.toml"),
        ("--cpus", "100000"),
        ("--out", "profile.csv"),
        pytest.param(("--device", "cuda"), marks=NO_GPU),
        pytest.param(("--device", "orin"), marks=NO_GPU),
        ("--device", "tpu"),
        ("compare", "/nonexistent/a.parquet", "/nonexistent/b.parquet"),
        ("compare", "a.parquet", "b.parquet", "--fail-on", "p99:5%"),
    ],
    ids=lambda argv: " ".join(argv),
)
def test_turbo_profile_refuses_before_importing_torch(tmp_path, argv):
    code, loaded, err = _probe(tmp_path, "profiler.cli", *argv)
    assert code == 2 and err.startswith("turbo-profile: error:") and err.count("\n") == 1, err
    assert loaded == []
    assert list(tmp_path.iterdir()) == [tmp_path / "report.json"]  # nothing written


def test_listing_and_comparing_need_no_torch(tmp_path):
    code, loaded, _ = _probe(tmp_path, "profiler.cli", "--list-configs", "--configs", "ed4-*")
    assert (code, loaded) == (0, [])
    from formats.profile import SAMPLE_SCHEMA, STAGE_SCHEMA, write_profile

    write_profile(
        tmp_path / "p.parquet", STAGE_SCHEMA.empty_table(), SAMPLE_SCHEMA.empty_table(), {}
    )
    code, loaded, _ = _probe(tmp_path, "profiler.cli", "compare", "p.parquet", "p.parquet")
    assert (code, loaded) == (0, [])


def test_list_configs_has_headers(capsys):
    from profiler.cli import main

    assert main(["--catalog", TINY, "--list-configs", "--services", "side"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == [
        "service",
        "config",
        "side",
        "model",
        "placement",
        "codec",
        "SLO",
        "ms",
    ]
    assert len(lines) == 1 + 7 and lines[1].split()[:3] == ["side", "v0-vehicle", "vehicle"]


@pytest.mark.parametrize(
    ("module", "argv"),
    [
        ("curves.cli", ("show", "/nonexistent.curves.zip", "--rtt", "20")),
        (
            "curves.cli",
            (
                "build",
                "--accuracy",
                "/nonexistent.csv",
                "--config-table",
                "/x.parquet",
                "-o",
                "b.zip",
            ),
        ),
        ("curves.cli", ("simulate", "/nonexistent.curves.zip", "--bandwidth", "fast")),
        ("evaluator.cli", ("--dataset", "/nonexistent.json", "-o", "acc.parquet")),
        ("evaluator.cli", ("--dataset", "coco.json", "--configs", "nothing-*", "-o", "a.parquet")),
    ],
    ids=lambda x: x if isinstance(x, str) else " ".join(x),
)
def test_curves_and_eval_refuse_without_torch(tmp_path, module, argv):
    coco = {"images": [{"id": 1, "file_name": "a.png", "width": 8, "height": 8}], "annotations": []}
    (tmp_path / "coco.json").write_text(json.dumps({**coco, "categories": []}))
    code, loaded, err = _probe(tmp_path, module, *argv)
    assert code == 2 and err.count("\n") == 1, err
    # the evaluator's dataset reader brings OpenCV; none of them imports torch or the models
    assert not {"torch", "torchvision", "effdet", "timm", "pipelines"} & set(loaded)
