"""Motion as the second task family end to end: its pipeline steps and what they share, the
profiler on a tiny motion catalog (scenes, payload and result sizes), scene refusals at the
CLI, `--list-models`, and `turbo-curves build` from motion rows of a profile."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from curves.build import build
from curves.compile import Settings
from curves.utility import critical_bandwidth
from formats.profile import read_profile
from formats.tables import codec_is_lossless
from models.catalog import load_catalog
from models.motion_payload import HISTORY_STEPS, TRACK_ATTRIBUTES
from models.registry import count_parameters
from pipelines import pipeline
from pipelines.motion import MotionFrame, Prediction, Received, Sent, motion_frame
from profiler.cli import main
from profiler.plan import build_plan
from profiler.scenes import generate_scene, resolve_scenes, scene_table, write_scene

CATALOG = str(Path(__file__).parent / "data" / "tiny_motion_catalog.toml")
IDS = ["mcnn-vehicle", "mtr-tracks-raw", "mtr-tracks-zstd", "mtr-tracks-float16"]
#: The tiny catalog's motion service: 48 agents at most, 2 centre agents.
CENTRES = 2
FAST = ["--samples", "2", "--warmup", "0", "--builtin-scenes", "2", "--threads", "1", "--quiet"]


@pytest.fixture()
def catalog(tiny_motion_models: None):
    return load_catalog(CATALOG)


def test_motion_catalog_and_codec_facts(catalog) -> None:
    assert [c.id for c in catalog.services["motion"].configurations] == IDS
    assert catalog.services["motion"].declared == {"max_agents": 48, "centre_agents": CENTRES}
    assert codec_is_lossless("zstd") and not codec_is_lossless("float16")


def test_motion_steps_sides_payload_and_result(catalog) -> None:
    service = catalog.services["motion"]
    vehicle, raw, zstd, half = (
        pipeline(catalog, service, c, "scenes") for c in service.configurations
    )
    assert [(s.spec.op, s.side) for s in vehicle.steps] == [
        ("rasterize", "vehicle"),
        ("infer", "vehicle"),
    ]
    assert vehicle.payload is None and vehicle.result is None
    assert [(s.spec.op, s.side) for s in raw.steps] == [
        ("serialize", "vehicle"),
        ("deserialize", "cloud"),
        ("mtr_inputs", "cloud"),
        ("infer", "cloud"),
    ]
    assert raw.payload is not None and raw.payload.after == 1
    assert raw.result is not None and raw.result.after == 4
    # the codec changes what is sent and decoded, not how MTR's inputs are built or run
    assert raw.steps[2:] == zstd.steps[2:] == half.steps[2:]
    assert raw.steps[0] != zstd.steps[0] and raw.payload != zstd.payload
    assert raw.result == zstd.result
    assert [s.accelerated for s in raw.steps] == [False, False, False, True]


def test_motion_steps_run_on_a_scene(catalog, tiny_motion_models: None) -> None:
    """The steps chain: tracks travel as bytes (zstd losslessly), the cloud predicts the
    centre agents in world metres, and the result counts the trajectories' float32 bytes."""
    service = catalog.services["motion"]
    frame = resolve_scenes(None, {"motion": (48, CENTRES)}, count=1)["motion"].frames[0]
    zstd = pipeline(catalog, service, service.configurations[2], "scenes")
    x: object = frame
    for step in zstd.steps:
        x = step.make("cpu").run(x)
        if isinstance(x, Sent):
            assert x.nbytes < frame.tracks.nbytes
        if isinstance(x, Received):  # the cloud reads the agents from what was sent
            assert np.array_equal(x.agents.centre_agents, frame.centre_agents)
            assert np.array_equal(x.agents.agent_types, frame.agent_types)
    assert isinstance(x, Prediction)
    assert x.trajectories.shape == (CENTRES, 6, 80, 2) and x.scores.shape == (CENTRES, 6)
    assert x.nbytes * 8 == CENTRES * 6 * 80 * 2 * 32
    rasters = pipeline(catalog, service, service.configurations[0], "scenes").steps[0]
    assert rasters.make("cpu").run(frame).shape == (CENTRES, 25, 64, 64)


def test_plan_shares_motion_stages(catalog) -> None:
    sets = resolve_scenes(None, {"motion": (48, CENTRES)}, count=1)
    plan = build_plan(catalog, catalog.select(), sets, "all")
    assert sorted(plan.measured) == sorted(
        [
            "rasterize/mcnn@scenes",
            "infer/mcnn",
            *(f"{op}/{c}@scenes" for op in ("serialize", "deserialize") for c in CODECS),
            "mtr_inputs/mtr@scenes",
            "infer/mtr",
        ]
    )
    assert plan.payloads == tuple(sorted(f"payload/{c}/tracks@scenes" for c in CODECS))
    assert plan.results == ("result/mtr@scenes",)
    assert build_plan(catalog, catalog.select(), sets, "vehicle").results == ()
    executed, naive = plan.executions(10, 0)
    assert naive > executed  # MTR inputs and inference run once for three codecs


CODECS = ("float16", "raw", "zstd")


def test_synthetic_scene_sets_are_deterministic_and_limited() -> None:
    a = resolve_scenes(None, {"m": (48, CENTRES)}, count=3, seed=5)["m"]
    b = resolve_scenes(None, {"m": (48, CENTRES)}, count=3, seed=5)["m"]
    c = resolve_scenes(None, {"m": (48, CENTRES)}, count=3, seed=6)["m"]
    assert a.sha256 == b.sha256 != c.sha256
    assert a.n_frames == 3 and a.kind == "scenes"
    assert all(len(f.centre_agents) <= CENTRES and f.tracks.shape[0] <= 48 for f in a.frames)
    assert all(isinstance(f, MotionFrame) for f in a.frames)


@pytest.fixture()
def motion_profile(tmp_path: Path, tiny_motion_models: None) -> Path:
    out = tmp_path / "motion.parquet"
    assert main(["--catalog", CATALOG, *FAST, "--task-samples", "motion=3", "--out", str(out)]) == 0
    return out


def test_profile_of_motion(motion_profile: Path) -> None:
    prof = read_profile(motion_profile)
    assert [e["config"] for e in prof.configurations] == IDS
    (source,) = prof.meta["frames"]["sources"]
    assert (source["kind"], source["name"], source["n_frames"]) == ("scenes", "scenes", 2)
    assert source["origin"].startswith("synthetic: seeds 0..1")
    timed = [r for r in prof.stages.values() if r["op"] not in ("payload", "result")]
    # --task-samples motion=3 overrides --samples 2 for the motion service's stages
    assert len(timed) == 10 and all(r["n"] == r["requested"] == 3 for r in timed)
    assert prof.meta["harness"]["task_samples"] == {"motion": 3}
    scenes = resolve_scenes(None, {"motion": (48, CENTRES)}, count=2)["motion"].frames
    for codec, bytes_per_value in (("raw", 4), ("float16", 2)):
        row = prof.stages[f"payload/{codec}/tracks@scenes"]
        assert row["n"] == 2
        # the tracks, with the header, the agents' types and the centre agents' indices
        sizes = [(f.tracks.shape[0] * HISTORY_STEPS * len(TRACK_ATTRIBUTES) * bytes_per_value
                  + 4 + f.tracks.shape[0] + len(f.centre_agents)) * 8
                 for f in scenes]  # fmt: skip
        assert row["bits_max"] == max(sizes)
    assert prof.stages["payload/zstd/tracks@scenes"]["bits_max"] < max(sizes) * 2
    result = prof.stages["result/mtr@scenes"]
    assert result["n"] == 2 and result["bits_p99"] == CENTRES * 6 * 80 * 2 * 32
    assert prof.configurations[1]["result"] == "result/mtr@scenes"
    assert prof.configurations[0]["result"] is None


def test_build_takes_motion_rows_and_charges_the_download(
    motion_profile: Path, tmp_path: Path
) -> None:
    accuracy = tmp_path / "acc.csv"
    accuracy.write_text(
        "service,config,accuracy,source\n"
        "motion,mcnn-vehicle,0.22,published\n"
        "motion,mtr-tracks-raw,0.40,published\n"
    )
    # an SLO no CPU run misses, so that no cloud configuration is late; a quick profile's
    # rows (3 samples, 2 scenes) are weak by design
    slo = {"detection": 150.0, "motion": 1e6}
    rtts = (0.0, 10.0, 20.0)  # the default grid would run to the 1e6 ms SLO
    plain = build(tmp_path / "a.zip", accuracy=accuracy, vehicle_profile=motion_profile,
                  settings=Settings(slo_ms=slo, rtt_ms=rtts), allow_weak=True)  # fmt: skip
    charged = build(tmp_path / "b.zip", accuracy=accuracy, vehicle_profile=motion_profile,
                    settings=Settings(slo_ms=slo, rtt_ms=rtts, charge_download=True),
                    allow_weak=True)  # fmt: skip
    rows = {c.row.config: c.row for c in plain.compilation.resolution.configurations}
    assert set(rows) == {"mcnn-vehicle", "mtr-tracks-raw", "mtr-tracks-zstd"}  # float16: lossy
    raw = rows["mtr-tracks-raw"]
    assert raw.service == "motion" and raw.output_bits == CENTRES * 6 * 80 * 2 * 32
    assert rows["mcnn-vehicle"].output_bits is None
    assert any("mtr-tracks-float16 (lossy, no accuracy)" in w for w in plain.warnings)

    def bandwidth(result, config: str) -> float:
        (curve,) = result.compilation.curves[0]
        return next(s.bandwidth_bps for s in curve.steps if s.config == config)

    # zstd (lossless, inheriting raw's accuracy, fewer bits) is the curve's cloud step
    zstd = rows["mtr-tracks-zstd"]
    assert zstd.output_bits == raw.output_bits and zstd.size_bits < raw.size_bits
    # b_c of the upload alone, and of upload plus download (whole bits/s, rounded up)
    assert bandwidth(plain, "mtr-tracks-zstd") == critical_bandwidth(
        zstd.size_bits, 1e6, zstd.t_exec_ms, 0.0
    )
    assert bandwidth(charged, "mtr-tracks-zstd") == critical_bandwidth(
        zstd.size_bits + zstd.output_bits, 1e6, zstd.t_exec_ms, 0.0
    )
    from curves.bundle import Bundle

    assert Bundle.load(tmp_path / "a.zip").manifest["charge_download"] is False
    assert Bundle.load(tmp_path / "b.zip").manifest["charge_download"] is True


def _bad_scenes(tmp_path: Path) -> dict[str, tuple[pa.Table, str]]:
    table = scene_table(generate_scene(4, agents=10))
    x = table["x"].to_numpy(zero_copy_only=False).copy()
    x[3] = np.nan
    crowded = scene_table(generate_scene(4, agents=60))
    return {
        "missing": (table.drop_columns(["vx"]), "lacks columns: vx"),
        "nan": (
            table.set_column(table.schema.get_field_index("x"), "x", pa.array(x, pa.float32())),
            "NaN or infinite x/y",
        ),
        "empty": (table.filter(pc.equal(table["kind"], "map")), "has no agents"),
        "crowded": (crowded, "60 agents, more than the maximum 48"),
    }


def test_bad_scene_files_are_refused_in_one_line(
    tmp_path: Path, tiny_motion_models: None, capsys: pytest.CaptureFixture[str]
) -> None:
    import pyarrow.parquet as pq

    for name, (table, message) in _bad_scenes(tmp_path).items():
        path = tmp_path / f"{name}.parquet"
        pq.write_table(table, path)
        out = tmp_path / f"{name}-profile.parquet"
        with pytest.raises(SystemExit) as exit_:
            main(["--catalog", CATALOG, *FAST, "--scenes", str(path), "--out", str(out)])
        assert exit_.value.code == 2
        err = capsys.readouterr().err.strip()
        assert message in err and str(path) in err and "\n" not in err, name
        assert not list(tmp_path.glob(f"{name}-profile*")), name


def test_scene_files_are_profiled(tmp_path: Path, tiny_motion_models: None) -> None:
    folder = tmp_path / "scenes"
    folder.mkdir()
    for seed in (1, 2, 3):
        write_scene(folder / f"s{seed}.parquet", generate_scene(seed, agents=20 + seed))
    out = tmp_path / "p.parquet"
    args = ["--catalog", CATALOG, *FAST, "--configs", "mtr-tracks-raw", "--role", "vehicle"]
    assert main([*args, "--scenes", str(folder), "--out", str(out)]) == 0
    prof = read_profile(out)
    (source,) = prof.meta["frames"]["sources"]
    assert (source["origin"], source["n_frames"]) == (str(folder), 3)
    row = prof.stages["payload/raw/tracks@scenes"]
    tracks = 23 * HISTORY_STEPS * len(TRACK_ATTRIBUTES) * 32  # the largest scene, s3
    assert row["bits_max"] == tracks + (4 + 23 + CENTRES) * 8  # header, types, centres


def test_list_models_json(
    isolated_registry: dict[str, object], capsys: pytest.CaptureFixture[str]
) -> None:
    for name in list(isolated_registry):
        if name not in ("tf_efficientdet_d0", "motioncnn-xception71", "mtr-waymo"):
            del isolated_registry[name]
    assert main(["--list-models", "--json"]) == 0
    models = {m["name"]: m for m in json.loads(capsys.readouterr().out)}
    assert {n: m["family"] for n, m in models.items()} == {
        "motioncnn-xception71": "motion",
        "mtr-waymo": "motion",
        "tf_efficientdet_d0": "efficientdet",
    }
    assert models["motioncnn-xception71"]["parameters"] == 42_275_406
    assert abs(models["mtr-waymo"]["parameters"] / 65.8e6 - 1) < 0.02
    assert models["tf_efficientdet_d0"]["parameters"] == count_parameters("tf_efficientdet_d0")
    assert main(["--list-models"]) == 0
    assert "mtr-waymo" in capsys.readouterr().out


def test_motion_frame_segments_the_stored_map() -> None:
    scene = generate_scene(2, agents=12)
    frame = motion_frame(scene.tracks, scene.road_map, scene.agent_types, scene.centre_agents)
    assert frame.segments.points.shape[1:] == (20, 7)
    assert frame.shape == scene.tracks.shape


@pytest.mark.parametrize("bad", ["motion", "motion=0", "motion=x"])
def test_task_samples_need_a_family_and_a_count(
    bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["--task-samples", bad, "--list-configs"])
    assert exit_.value.code == 2
    assert "expected TASK_FAMILY=N" in capsys.readouterr().err
