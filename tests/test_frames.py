"""Frame sources: built-in mosaics, image folders, Waymo Parquet files and ``--frames``."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipelines import size_bits
from profiler.frames import (
    WAYMO_CAMERA,
    WAYMO_IMAGE,
    WAYMO_SEGMENT,
    WAYMO_TIMESTAMP,
    FrameError,
    FrameSet,
    builtin_frames,
    frames_digest,
    load_directory,
    load_waymo_parquet,
    resolve_frames,
)

WAYMO_SERVICES = {
    "front": (1920, 1280),
    "front_left": (1920, 1280),
    "front_right": (1920, 1280),
    "side_left": (1920, 886),
    "side_right": (1920, 886),
}
SMALL = {"front": (64, 48), "side_left": (64, 32)}
SAME_SIZE = {"front": (6, 4), "side_left": (6, 4)}  # services that can share one folder


@pytest.fixture(scope="module")
def builtin() -> dict[str, FrameSet]:
    return builtin_frames(WAYMO_SERVICES)


def _jpeg_bits(frame: np.ndarray, quality: int = 90) -> int:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return len(buf) * 8


def _png_bits(frame: np.ndarray) -> int:
    ok, buf = cv2.imencode(".png", frame)
    assert ok
    return len(buf) * 8


def _write(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def _at(path: object) -> str:
    """Regex for a message that ends by naming ``path``."""
    return re.escape(f": {path}") + "$"


def _solid(height: int, width: int, rgb: tuple[int, int, int]) -> np.ndarray:
    return np.full((height, width, 3), rgb, np.uint8)


def _raw_bits(fs: FrameSet) -> tuple[int, ...]:
    """Per-frame bits of the uncompressed frame on the wire, as the profiler computes them."""
    return tuple(size_bits(frame) for frame in fs.frames)


# --- built-in set --------------------------------------------------------------------------


def test_builtin_shapes_dtype_and_sharing(builtin: dict[str, FrameSet]) -> None:
    assert list(builtin) == list(WAYMO_SERVICES)
    for service, (width, height) in WAYMO_SERVICES.items():
        fs = builtin[service]
        assert fs.name == f"builtin-{width}x{height}"
        assert fs.origin == "builtin"
        assert (fs.width, fs.height, fs.n_frames) == (width, height, 4)
        assert _raw_bits(fs) == (width * height * 3 * 8,) * 4
        assert len(fs.files) == 4
        for frame in fs.frames:
            assert frame.shape == (height, width, 3)
            assert frame.dtype == np.uint8
            assert frame.flags.c_contiguous
    assert builtin["front"] is builtin["front_left"] is builtin["front_right"]
    assert builtin["side_left"] is builtin["side_right"]
    assert builtin["front"] is not builtin["side_left"]
    assert len(set(builtin.values())) == 2  # hashable, by identity
    assert _raw_bits(builtin["front"])[0] == 58_982_400  # 58.98 Mb, as the paper's raw image


def test_builtin_frames_differ_and_are_read_only(builtin: dict[str, FrameSet]) -> None:
    for fs in (builtin["front"], builtin["side_left"]):
        digests = {frame.tobytes() for frame in fs.frames}
        assert len(digests) == fs.n_frames
        with pytest.raises(ValueError):
            fs.frames[0][0, 0, 0] = 1


def test_builtin_content_compresses_like_photographs(builtin: dict[str, FrameSet]) -> None:
    for fs in (builtin["front"], builtin["side_left"]):
        for frame, raw in zip(fs.frames, _raw_bits(fs), strict=True):
            assert raw / _jpeg_bits(frame) > 5
            assert frame.std() > 20  # not flat colour
        assert _raw_bits(fs)[0] / _png_bits(fs.frames[0]) > 1.2
    noise = np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8)
    assert noise.size * 8 / _jpeg_bits(noise) < 5  # the threshold tells photographs from noise
    assert noise.size * 8 / _png_bits(noise) < 1.2


def test_builtin_is_deterministic(builtin: dict[str, FrameSet]) -> None:
    again = builtin_frames(WAYMO_SERVICES)
    for service in WAYMO_SERVICES:
        assert again[service].sha256 == builtin[service].sha256
        assert all(
            np.array_equal(a, b)
            for a, b in zip(again[service].frames, builtin[service].frames, strict=True)
        )
    assert builtin["front"].sha256 != builtin["side_left"].sha256


def test_builtin_odd_sizes_and_count() -> None:
    sets = builtin_frames({"tiny": (1, 1), "odd": (1001, 7), "big": (3000, 2100)}, n_frames=2)
    assert sets["tiny"].frames[0].shape == (1, 1, 3)
    assert sets["odd"].frames[1].shape == (7, 1001, 3)
    assert sets["big"].frames[0].shape == (2100, 3000, 3)
    assert {fs.n_frames for fs in sets.values()} == {2}
    assert builtin_frames({}) == {}


def test_builtin_bad_arguments() -> None:
    with pytest.raises(FrameError, match="at least 1"):
        builtin_frames(SMALL, n_frames=0)
    with pytest.raises(FrameError, match=r"'cam'.*0x10"):
        builtin_frames({"cam": (0, 10)})


# --- FrameSet and digests ------------------------------------------------------------------


def test_frameset_rejects_bad_frames() -> None:
    with pytest.raises(FrameError, match="no frames: here"):
        FrameSet("x", "here", (), ())
    with pytest.raises(FrameError, match="file labels"):
        FrameSet("x", "here", (_solid(2, 2, (0, 0, 0)),), ())
    with pytest.raises(FrameError, match="RGB uint8"):
        FrameSet("x", "here", (np.zeros((2, 2), np.uint8),), ("a",))
    with pytest.raises(FrameError, match="C-contiguous"):
        FrameSet("x", "here", (_solid(4, 4, (0, 0, 0))[:, ::2],), ("a",))


def test_sha256_covers_shape_and_bytes() -> None:
    flat = np.zeros((2, 6, 3), np.uint8)
    a = FrameSet("x", "o", (flat,), ("a",))
    b = FrameSet("x", "o", (flat.reshape(4, 3, 3).copy(),), ("a",))
    c = FrameSet("x", "o", (flat.copy(),), ("other-label",))
    assert a.sha256 != b.sha256  # same bytes, different shape
    assert a.sha256 == c.sha256  # labels are not content
    mixed = FrameSet("x", "o", (flat, _solid(3, 3, (1, 2, 3))), ("a", "b"))
    assert (mixed.width, mixed.height) == (None, None)


def test_frames_digest(builtin: dict[str, FrameSet]) -> None:
    sets = list(builtin.values())
    distinct = [builtin["front"], builtin["side_left"]]
    assert frames_digest(sets) == frames_digest(distinct) == frames_digest(distinct[::-1])
    assert frames_digest(distinct) != frames_digest(distinct[:1])
    renamed = FrameSet("other", "builtin", builtin["front"].frames, builtin["front"].files)
    assert frames_digest([renamed]) != frames_digest(distinct[:1])


# --- folders -------------------------------------------------------------------------------


def test_load_directory_sorts_filters_and_converts(tmp_path: Path) -> None:
    _write(tmp_path / "b.png", _solid(8, 10, (255, 0, 0)))
    _write(tmp_path / "a.JPG", _solid(8, 10, (0, 255, 0)))
    _write(tmp_path / "c.bmp", _solid(6, 12, (0, 0, 255)))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "d.png").mkdir()
    fs = load_directory(tmp_path, "front")
    assert (fs.name, fs.origin) == ("front", str(tmp_path))
    assert fs.files == ("a.JPG", "b.png", "c.bmp")
    assert (fs.width, fs.height) == (None, None)
    green, red, blue = fs.frames
    assert red.shape == (8, 10, 3)
    assert (red[..., 0] == 255).all() and (red[..., 1:] == 0).all()  # BGR -> RGB
    assert (blue[..., 2] == 255).all() and (blue[..., :2] == 0).all()
    assert np.abs(green.astype(int) - (0, 255, 0)).max() <= 2  # JPEG, nearly exact
    assert all(f.dtype == np.uint8 and f.flags.c_contiguous for f in fs.frames)


def test_load_directory_max_frames(tmp_path: Path) -> None:
    for i in range(5):
        _write(tmp_path / f"{i:03d}.png", _solid(4, 4, (i, i, i)))
    fs = load_directory(tmp_path, "frames", max_frames=2)
    assert fs.files == ("000.png", "001.png")
    assert (fs.width, fs.height, fs.n_frames) == (4, 4, 2)
    with pytest.raises(FrameError, match="max_frames"):
        load_directory(tmp_path, "frames", max_frames=0)


def test_load_directory_errors(tmp_path: Path) -> None:
    missing = tmp_path / "missing"
    with pytest.raises(FrameError, match=f"does not exist{_at(missing)}"):
        load_directory(missing, "x")
    a_file = tmp_path / "file.png"
    a_file.write_bytes(b"")
    with pytest.raises(FrameError, match=f"not a directory{_at(a_file)}"):
        load_directory(a_file, "x")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FrameError, match=f"empty{_at(empty)}"):
        load_directory(empty, "x")
    no_images = tmp_path / "no_images"
    no_images.mkdir()
    (no_images / "readme.txt").write_text("hi")
    with pytest.raises(FrameError, match=f"no images .*{_at(no_images)}"):
        load_directory(no_images, "x")
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    _write(corrupt / "a.png", _solid(4, 4, (1, 2, 3)))
    (corrupt / "b.jpg").write_bytes(b"\xff\xd8 definitely not a jpeg")
    with pytest.raises(FrameError, match=f"truncated JPEG .*{_at(corrupt / 'b.jpg')}"):
        load_directory(corrupt, "x")


# --- Waymo Parquet -------------------------------------------------------------------------

_COLOURS = {1: (200, 30, 30), 2: (30, 200, 30), 3: (30, 30, 200), 4: (200, 200, 30)}


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def _waymo_file(path: Path, cameras: tuple[int, ...] = (1, 2, 3, 4), **override: list) -> Path:
    """Rows for timestamps 3, 1, 2 (out of order) x cameras, in small row groups."""
    rows = [(ts, cam) for ts in (3, 1, 2) for cam in cameras]
    columns = {
        WAYMO_SEGMENT: ["seg-a"] * len(rows),
        WAYMO_TIMESTAMP: [ts for ts, _ in rows],
        WAYMO_CAMERA: [cam for _, cam in rows],
        **override,
    }
    if WAYMO_IMAGE not in columns:
        columns[WAYMO_IMAGE] = [_jpeg(_solid(16 + ts, 24, _COLOURS[cam])) for ts, cam in rows]
    table = pa.table(
        {
            name: pa.array(values, pa.binary() if name == WAYMO_IMAGE else None)
            for name, values in columns.items()
        }
    )
    pq.write_table(table, path, row_group_size=5)
    return path


def test_load_waymo_parquet_per_camera(tmp_path: Path) -> None:
    path = _waymo_file(tmp_path / "camera_image.parquet")
    sets = load_waymo_parquet(path)
    assert list(sets) == ["front", "front_left", "front_right", "side_left"]
    front = sets["front"]
    assert (front.name, front.origin) == ("front", str(path))
    assert front.files == ("seg-a/1/front", "seg-a/2/front", "seg-a/3/front")
    assert [f.shape for f in front.frames] == [(17, 24, 3), (18, 24, 3), (19, 24, 3)]
    for service, cam in (("front", 1), ("front_right", 3)):
        mean = sets[service].frames[0].reshape(-1, 3).mean(axis=0)
        assert np.abs(mean - _COLOURS[cam]).max() < 6  # decoded as RGB
    limited = load_waymo_parquet(path, max_frames=2)
    assert limited["side_left"].files == ("seg-a/1/side_left", "seg-a/2/side_left")


def test_load_waymo_parquet_errors(tmp_path: Path) -> None:
    no_image = tmp_path / "no_image.parquet"
    pq.write_table(pa.table({WAYMO_SEGMENT: ["s"], WAYMO_CAMERA: [1]}), no_image)
    with pytest.raises(
        FrameError, match=f"missing columns .*{re.escape(WAYMO_IMAGE)}.*{_at(no_image)}"
    ):
        load_waymo_parquet(no_image)
    empty = _waymo_file(tmp_path / "empty.parquet", cameras=())
    with pytest.raises(FrameError, match=f"no camera frames{_at(empty)}"):
        load_waymo_parquet(empty)
    unknown = _waymo_file(tmp_path / "unknown.parquet", cameras=(7,), **{WAYMO_IMAGE: [b""] * 3})
    with pytest.raises(FrameError, match=f"unknown camera_name 7 .*{_at(unknown)}"):
        load_waymo_parquet(unknown)
    bad_jpeg = _waymo_file(tmp_path / "bad.parquet", cameras=(1,), **{WAYMO_IMAGE: [b"x"] * 3})
    with pytest.raises(FrameError, match=f"cannot decode JPEG of seg-a/1/front{_at(bad_jpeg)}"):
        load_waymo_parquet(bad_jpeg)
    null_image = _waymo_file(tmp_path / "null.parquet", cameras=(1,), **{WAYMO_IMAGE: [None] * 3})
    with pytest.raises(FrameError, match=f"no image bytes{_at(null_image)}"):
        load_waymo_parquet(null_image)
    not_parquet = tmp_path / "text.parquet"
    not_parquet.write_text("hello")
    with pytest.raises(FrameError, match=f"cannot read Parquet .*{_at(not_parquet)}"):
        load_waymo_parquet(not_parquet)
    with pytest.raises(FrameError, match="cannot read Parquet"):
        load_waymo_parquet(tmp_path / "absent.parquet")


# --- --frames ------------------------------------------------------------------------------


def test_resolve_builtin() -> None:
    specs: tuple[list[str] | None, ...] = (None, [])
    for spec in specs:
        sets = resolve_frames(spec, SMALL, builtin_count=2)
        assert sets["front"].name == "builtin-64x48"
        assert sets["front"].n_frames == 2


def test_resolve_one_folder_for_all(tmp_path: Path) -> None:
    for i in range(3):
        _write(tmp_path / f"{i}.png", _solid(4, 6, (i, 0, 0)))
    sets = resolve_frames([str(tmp_path)], SAME_SIZE, max_frames=2)
    assert sets["front"] is sets["side_left"]
    assert (sets["front"].name, sets["front"].n_frames) == ("frames", 2)


def test_resolve_per_service_folders(tmp_path: Path) -> None:
    for service, (width, height) in SMALL.items():
        (tmp_path / service).mkdir()
        _write(tmp_path / service / "0.png", _solid(height, width, (9, 9, 9)))
    spec = [f"{service}={tmp_path / service}" for service in SMALL]
    sets = resolve_frames(spec, SMALL)
    assert {service: fs.name for service, fs in sets.items()} == {s: s for s in SMALL}
    assert sets["side_left"].origin == str(tmp_path / "side_left")
    with pytest.raises(FrameError, match=r"no folder for service.*side_left"):
        resolve_frames(spec[:1], SMALL)
    with pytest.raises(FrameError, match=r"unknown service 'rear'.*: /x$"):
        resolve_frames([*spec, "rear=/x"], SMALL)
    with pytest.raises(FrameError, match="'front' given twice"):
        resolve_frames([*spec, spec[0]], SMALL)
    with pytest.raises(FrameError, match="no folder after front="):
        resolve_frames(["front=", spec[1]], SMALL)
    with pytest.raises(FrameError, match="mix of DIR and SERVICE=DIR"):
        resolve_frames([spec[0], str(tmp_path)], SMALL)
    with pytest.raises(FrameError, match=r"does not exist: /nowhere$"):
        resolve_frames(["front=/nowhere", spec[1]], SMALL)


def test_services_naming_the_same_folder_share_one_set(tmp_path: Path) -> None:
    _write(tmp_path / "0.png", _solid(4, 6, (9, 9, 9)))
    sets = resolve_frames([f"{service}={tmp_path}" for service in SAME_SIZE], SAME_SIZE)
    first = next(iter(SAME_SIZE))
    assert all(fs is sets[first] for fs in sets.values())
    assert sets[first].name == first


def test_resolve_bad_specs(tmp_path: Path) -> None:
    with pytest.raises(FrameError, match="give one DIR"):
        resolve_frames([str(tmp_path), str(tmp_path)], SMALL)
    with pytest.raises(FrameError, match="empty --frames entry"):
        resolve_frames([""], SMALL)
    with pytest.raises(FrameError, match=f"empty{_at(tmp_path)}"):
        resolve_frames([str(tmp_path)], SMALL)
    odd = tmp_path / "run=1"
    odd.mkdir()
    _write(odd / "0.png", _solid(4, 6, (0, 0, 0)))
    assert resolve_frames([str(odd)], SAME_SIZE)["front"].origin == str(odd)  # not SERVICE=


def test_resolve_waymo(tmp_path: Path) -> None:
    path = _waymo_file(tmp_path / "seg.PARQUET")
    services = {"front": (24, 17), "side_left": (24, 17)}  # the frames of timestamp 1
    sets = resolve_frames([str(path)], services, max_frames=1)
    assert list(sets) == ["front", "side_left"]
    assert sets["front"].files == ("seg-a/1/front",)
    with pytest.raises(FrameError, match=f"service\\(s\\) side_right in{_at(path)}"):
        resolve_frames([str(path)], {**services, "side_right": (24, 17)})


def test_frames_must_have_their_service_size(tmp_path: Path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    _write(shared / "0.png", _solid(48, 64, (9, 9, 9)))
    _write(shared / "1.png", _solid(48, 64, (8, 8, 8)))
    # One folder for services of two sizes: the side camera's frames would be the front's.
    with pytest.raises(FrameError) as err:
        resolve_frames([str(shared)], SMALL)
    assert str(err.value) == (
        f"frames in {shared} are 64x48, service side_left is 64x32 "
        "(give it its own folder with SERVICE=DIR)"
    )
    with pytest.raises(FrameError, match=r"service side_left is 64x32 \(give it its own"):
        resolve_frames([f"{s}={shared}" for s in SMALL], SMALL)
    # A service's own folder of the wrong size: no hint to give it one.
    side = tmp_path / "side"
    side.mkdir()
    _write(side / "0.png", _solid(30, 64, (9, 9, 9)))
    with pytest.raises(FrameError) as err:
        resolve_frames([f"front={shared}", f"side_left={side}"], SMALL)
    assert str(err.value) == f"frames in {side} are 64x30, service side_left is 64x32"
    # Frames of mixed sizes: the odd one is named.
    _write(side / "1.png", _solid(32, 64, (9, 9, 9)))
    _write(side / "0.png", _solid(32, 64, (9, 9, 9)))
    _write(side / "2.png", _solid(32, 60, (9, 9, 9)))
    with pytest.raises(FrameError) as err:
        resolve_frames([f"front={shared}", f"side_left={side}"], SMALL)
    assert str(err.value) == f"frame 2.png in {side} is 60x32, service side_left is 64x32"
    assert "\n" not in str(err.value)
    sets = resolve_frames([f"front={shared}", f"side_left={side}"], SMALL, max_frames=2)
    assert (sets["side_left"].width, sets["side_left"].height) == (64, 32)


@pytest.mark.parametrize("keep", [0.5, 0.98])
def test_a_truncated_jpeg_is_refused_not_measured(tmp_path: Path, keep: float) -> None:
    """libjpeg decodes a short stream with a warning into partly grey pixels: refused."""
    folder = tmp_path / "frames"
    folder.mkdir()
    noise = np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    ok, encoded = cv2.imencode(".jpg", noise)
    assert ok
    data = encoded.tobytes()
    (folder / "a.jpg").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(FrameError, match=f"truncated JPEG .*{_at(folder / 'a.jpg')}"):
        load_directory(folder, "x")
    (folder / "a.jpg").write_bytes(data[: int(len(data) * keep)] + b"\xff\xd9")  # EOI, data short
    with pytest.raises(
        FrameError, match=f"corrupt JPEG \\(libjpeg: Corrupt JPEG data.*{_at(folder / 'a.jpg')}"
    ):
        load_directory(folder, "x")
