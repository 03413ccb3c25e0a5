"""Dataset readers on the committed fixtures (tests/fixtures/make_fixtures.py) and on the bundled real data."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from abp_train.data import (
    DatasetError,
    Episode,
    EpisodeSet,
    decode_image,
    detect_format,
    load_episodes,
    parse_columns,
)

from conftest import FIXTURES, G1_DATA
from make_fixtures import ACTION_NAMES, EPISODE_LENGTHS, IMAGE_HEIGHT, IMAGE_WIDTH, STATE_NAMES, expected_episode, jpeg

#: Largest per-pixel error JPEG (quality 95) leaves on the smooth fixture frames, in 8-bit levels.
JPEG_MAX_ERROR = 8


def assert_same_values(episodes: EpisodeSet, atol: float) -> None:
    assert [len(ep) for ep in episodes.episodes] == list(EPISODE_LENGTHS)
    for i, ep in enumerate(episodes.episodes):
        want = expected_episode(i)
        np.testing.assert_allclose(ep.state, want["state"], rtol=0, atol=atol)
        np.testing.assert_allclose(ep.action, want["action"], rtol=0, atol=atol)


@pytest.mark.parametrize(
    "name,fmt", [("hdf5", "hdf5"), ("lerobot_v2", "lerobot"), ("lerobot_v3", "lerobot"), ("sim", "sim"), ("npy", "npy")]
)
def test_detect_format(name: str, fmt: str) -> None:
    assert detect_format(FIXTURES / name) == fmt


def test_hdf5_reader_returns_states_actions_and_jpeg_frames() -> None:
    eps = load_episodes(FIXTURES / "hdf5")
    assert_same_values(eps, atol=0.0)
    assert eps.cameras == ["top"]
    assert eps.extras == {}
    for i, ep in enumerate(eps.episodes):
        want = expected_episode(i)["images"]
        for k in (0, len(ep) - 1):
            frame = ep.images["top"][k]
            if i != 1:  # variable-length layout: the exact bytes that were written
                assert frame == jpeg(want[k])
            decoded = decode_image(frame)  # the padded layout decodes too (JPEG ignores trailing zeros)
            assert decoded.shape == (IMAGE_HEIGHT, IMAGE_WIDTH, 3)
            assert np.abs(decoded.astype(int) - want[k]).max() <= JPEG_MAX_ERROR


def test_decode_image_resizes_to_width_height() -> None:
    frame = expected_episode(0)["images"][0]
    out = decode_image(jpeg(frame), (16, 12))
    assert out.shape == (12, 16, 3)
    raw = decode_image(frame)  # raw arrays pass through unchanged
    np.testing.assert_array_equal(raw, frame)


def test_corrupt_jpeg_is_a_dataset_error() -> None:
    with pytest.raises(DatasetError, match="cannot decode image"):
        decode_image(b"\xff\xd8 not a jpeg")


@pytest.mark.parametrize("name", ["lerobot_v2", "lerobot_v3"])
def test_lerobot_reader_groups_and_orders_episodes(name: str) -> None:
    eps = load_episodes(FIXTURES / name)
    assert_same_values(eps, atol=1e-6)  # stored as float32
    assert eps.state_names == STATE_NAMES  # from {"motors": [...]} in info.json
    assert eps.action_names == ACTION_NAMES
    assert eps.rate_hz == 30.0
    assert [ep.name for ep in eps.episodes] == ["episode_000000", "episode_000001", "episode_000002"]


def test_lerobot_missing_frame_is_refused(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = tmp_path / "ds"
    shutil.copytree(FIXTURES / "lerobot_v2", root)
    path = root / "data" / "chunk-000" / "episode_000001.parquet"
    table = pq.read_table(path)
    pq.write_table(table.filter(pa.array([k != 4 for k in range(table.num_rows)])), path)
    with pytest.raises(DatasetError, match="episode 1 has missing or repeated frame_index"):
        load_episodes(root)


def test_lerobot_missing_column_names_the_columns(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    root = tmp_path / "ds"
    shutil.copytree(FIXTURES / "lerobot_v2", root)
    path = root / "data" / "chunk-000" / "episode_000000.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["action"]), path)
    with pytest.raises(DatasetError, match="no column 'action'"):
        load_episodes(root)


def test_sim_reader_reads_csv_and_npz_with_extras() -> None:
    eps = load_episodes(FIXTURES / "sim")
    assert_same_values(eps, atol=0.0)  # CSV written with repr(): exact round trip
    assert eps.extras == {"block": (3,)}
    assert eps.state_names == STATE_NAMES and eps.action_names == ACTION_NAMES
    for i, ep in enumerate(eps.episodes):
        np.testing.assert_array_equal(ep.extras["block"], expected_episode(i)["block"])


def test_sim_reader_refuses_other_formats_and_missing_columns(tmp_path: Path) -> None:
    root = tmp_path / "sim"
    shutil.copytree(FIXTURES / "sim", root)
    meta = json.loads((root / "meta.json").read_text())
    (root / "meta.json").write_text(json.dumps({**meta, "version": 2}))
    with pytest.raises(DatasetError, match="version 2"):
        load_episodes(root)
    (root / "meta.json").write_text(json.dumps({**meta, "state_names": STATE_NAMES + ["extra_joint"]}))
    with pytest.raises(DatasetError, match="missing columns state.3"):
        load_episodes(root)


def test_sim_reader_refuses_non_numeric_cells(tmp_path: Path) -> None:
    root = tmp_path / "sim"
    shutil.copytree(FIXTURES / "sim", root)
    csv_path = root / "episode_000000.csv"
    lines = csv_path.read_text().splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[2], "nan?", 1)
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="non-numeric"):
        load_episodes(root)


def test_npy_reader() -> None:
    eps = load_episodes(FIXTURES / "npy")
    assert_same_values(eps, atol=0.0)
    assert eps.action_names == ACTION_NAMES
    assert eps.state_names == []  # action_names.txt has 2 names, the state has 3 columns


def test_g1_real_data_and_column_selection() -> None:
    eps = load_episodes(G1_DATA)
    assert len(eps.episodes) == 20
    assert sum(len(ep) for ep in eps.episodes) == 7844
    assert eps.episodes[0].state_dim == 26 and eps.episodes[0].action_dim == 26
    right = eps.select_columns(parse_columns("7:14"), parse_columns("7:14"))
    assert right.action_names[0] == "kRightShoulderPitch" and len(right.action_names) == 7
    np.testing.assert_array_equal(right.episodes[3].action, eps.episodes[3].action[:, 7:14])


def test_episode_validation() -> None:
    with pytest.raises(DatasetError, match="3 states but 4 actions"):
        Episode(np.zeros((3, 2)), np.zeros((4, 2)), name="bad")
    with pytest.raises(DatasetError, match="NaN or Inf"):
        Episode(np.zeros((2, 2)), np.array([[0.0, np.inf], [0.0, 0.0]]))
    with pytest.raises(DatasetError, match="empty"):
        Episode(np.zeros((0, 2)), np.zeros((0, 2)))
    with pytest.raises(DatasetError, match="state/action dims"):
        EpisodeSet([Episode(np.zeros((2, 2)), np.zeros((2, 1))), Episode(np.zeros((2, 3)), np.zeros((2, 1)))])


def test_unknown_layout_and_column_specs(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no known dataset layout"):
        load_episodes(tmp_path)
    assert parse_columns("7:14") == slice(7, 14)
    assert parse_columns(":3") == slice(None, 3)
    assert parse_columns("") is None
    with pytest.raises(ValueError, match="START:END"):
        parse_columns("7")


def _sim_recording_with_frames(root: Path) -> list[list[tuple[int, int, int]]]:
    """A copy of the sim fixture's CSV episode with two cameras' frames, as `abp-sim record --cameras`
    writes them (JPEGs appended per camera, offsets and lengths in the CSV); returns each camera's
    colour per step."""
    shutil.copytree(FIXTURES / "sim", root)
    for npz in root.glob("episode_*.npz"):
        npz.unlink()
    meta = json.loads((root / "meta.json").read_text())
    cams = ["front", "side"]
    meta["cameras"] = [{"name": c, "width": 16, "height": 8, "encoding": "jpeg"} for c in cams]
    (root / "meta.json").write_text(json.dumps(meta))
    from PIL import Image

    colours = []
    for csv_path in sorted(root.glob("episode_*.csv")):
        lines = csv_path.read_text().splitlines()
        steps = len(lines) - 1
        header = lines[0] + "".join(f",frame.{c}.offset,frame.{c}.bytes" for c in cams)
        cols = [[] for _ in range(steps)]
        for k, cam in enumerate(cams):
            blob = b""
            for step in range(steps):
                colour = (10 * step % 256, 40 * k + 30, 200)
                if k == 0:
                    colours.append(colour)
                buf = io.BytesIO()
                Image.new("RGB", (16, 8), colour).save(buf, format="JPEG", quality=95)
                cols[step] += [str(len(blob)), str(len(buf.getvalue()))]
                blob += buf.getvalue()
            csv_path.with_name(f"{csv_path.stem}.{cam}.jpgs").write_bytes(blob)
        csv_path.write_text("\n".join([header] + [f"{l},{','.join(c)}" for l, c in zip(lines[1:], cols)]) + "\n")
    return colours


def test_sim_reader_reads_recorded_frames(tmp_path: Path) -> None:
    root = tmp_path / "sim"
    colours = _sim_recording_with_frames(root)
    eps = load_episodes(root)
    assert eps.cameras == ["front", "side"]
    frames = [f for ep in eps.episodes for f in ep.images["front"]]
    assert len(frames) == len(colours)
    for frame, colour in zip(frames, colours):
        pixels = decode_image(frame)
        assert pixels.shape == (8, 16, 3)
        # A flat JPEG block decodes to its colour within the codec's rounding.
        assert np.abs(pixels.astype(int) - np.array(colour)).max() <= 2


def test_sim_reader_refuses_frames_outside_their_file(tmp_path: Path) -> None:
    root = tmp_path / "sim"
    _sim_recording_with_frames(root)
    frames = sorted(root.glob("episode_*.front.jpgs"))[0]
    frames.write_bytes(frames.read_bytes()[:100])
    with pytest.raises(DatasetError, match="lies outside"):
        load_episodes(root)
    frames.unlink()
    with pytest.raises(DatasetError, match="cannot read the frames of camera 'front'"):
        load_episodes(root)


def test_select_observations_keeps_only_the_named_cameras_and_extras(tmp_path: Path) -> None:
    root = tmp_path / "sim"
    _sim_recording_with_frames(root)
    eps = load_episodes(root)
    assert eps.cameras == ["front", "side"] and list(eps.extras) == ["block"]
    pixels_only = eps.select_observations(None, [])
    assert pixels_only.cameras == ["front", "side"] and pixels_only.extras == {}
    front = eps.select_observations(["front"], None)
    assert front.cameras == ["front"] and list(front.extras) == ["block"]
    for ep, orig in zip(pixels_only.episodes, eps.episodes):
        np.testing.assert_array_equal(ep.state, orig.state)
        np.testing.assert_array_equal(ep.action, orig.action)
    with pytest.raises(DatasetError, match=r"extras \['velocity'\] are not in the recording"):
        eps.select_observations(None, ["velocity"])
    with pytest.raises(DatasetError, match=r"cameras \['wrist'\] are not in the recording"):
        eps.select_observations(["wrist"], None)


def test_sim_reader_reads_every_extra_meta_lists(tmp_path: Path) -> None:
    """A push recording as `abp-sim record --task push` writes it: `block` and `target` listed in meta.json,
    their columns `extra.block.0..5` then `extra.target.0..5` (the stack task's `base` is written the same
    way); the reader needs nothing task-specific."""
    root = tmp_path / "push"
    root.mkdir()
    names = ["j1", "j2", "j3", "j4", "j5", "j6", "gripper"]
    meta = {
        "format": "abp-sim-episodes",
        "version": 1,
        "state_names": names,
        "action_names": names,
        "extras": [{"name": "block", "shape": [6]}, {"name": "target", "shape": [6]}],
        "rate_hz": 30.0,
        "task": {"name": "push"},
    }
    (root / "meta.json").write_text(json.dumps(meta))
    header = ["time_s", *(f"state.{i}" for i in range(7)), *(f"action.{i}" for i in range(7))]
    header += [*(f"extra.block.{i}" for i in range(6)), *(f"extra.target.{i}" for i in range(6))]
    header += ["phase", "held", "success"]
    rows = []
    for k in range(4):
        block = [0.3 + 0.01 * k, -0.02, -0.02, 0.01, 0.0, 0.0]
        target = [0.25, 0.05 + 0.001 * k, -0.04, -0.03, 0.0, 0.0]
        rows.append([k / 30, *[0.1 * k] * 7, *[0.2 * k] * 7, *block, *target, 6, 0, int(k == 3)])
    lines = [",".join(header)] + [",".join(repr(float(v)) for v in r) for r in rows]
    (root / "episode_000000.csv").write_text("\n".join(lines) + "\n")
    eps = load_episodes(root)
    assert eps.extras == {"block": (6,), "target": (6,)}
    ep = eps.episodes[0]
    np.testing.assert_array_equal(ep.extras["block"], np.array([r[15:21] for r in rows]))
    np.testing.assert_array_equal(ep.extras["target"], np.array([r[21:27] for r in rows]))
    np.testing.assert_array_equal(ep.state, np.array([r[1:8] for r in rows]))
    assert list(eps.select_observations(None, ["target"]).extras) == ["target"]
