"""Small LeRobot v2.1 / v3.0 datasets with camera videos, written with pyarrow and PyAV for the tests.

Every frame carries its (episode, frame, camera) as a 9-bit code drawn as black/white blocks on a 4 x 3
grid (:func:`frame_pixels`), big enough to survive lossy codecs and a resize, so :func:`read_code` tells
exactly which frame a loaded step got.
"""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

#: Recorded size of the generated videos (W, H).
WIDTH, HEIGHT = 64, 48
FPS = 30
#: Camera feature keys of the generated datasets and the camera names the reader gives them.
CAMERA_KEYS = {"observation.images.front": "front", "observation.images.wrist": "wrist"}
EPISODE_LENGTHS = [12, 9, 15]
GRID_COLS, GRID_ROWS = 4, 3
FRAME_BITS, EPISODE_BITS = 5, 3

os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its configuration at info level otherwise


def frame_pixels(episode: int, frame: int, camera: int, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """An [H, W, 3] uint8 frame whose blocks spell frame | episode << 5 | camera << 8 in binary."""
    code = frame | episode << FRAME_BITS | camera << (FRAME_BITS + EPISODE_BITS)
    img = np.zeros((height, width, 3), dtype=np.uint8)
    bw, bh = width // GRID_COLS, height // GRID_ROWS
    for bit in range(GRID_COLS * GRID_ROWS):
        if code >> bit & 1:
            col, row = bit % GRID_COLS, bit // GRID_COLS
            img[row * bh : (row + 1) * bh, col * bw : (col + 1) * bw] = 255
    return img


def read_code(img: np.ndarray) -> tuple[int, int, int]:
    """(episode, frame, camera) of a frame drawn by :func:`frame_pixels`, at any size."""
    height, width = img.shape[:2]
    bw, bh = width / GRID_COLS, height / GRID_ROWS
    code = 0
    for bit in range(GRID_COLS * GRID_ROWS):
        col, row = bit % GRID_COLS, bit // GRID_COLS
        block = img[int((row + 0.25) * bh) : int((row + 0.75) * bh), int((col + 0.25) * bw) : int((col + 0.75) * bw)]
        code |= int(block.mean() > 127) << bit
    frame_mask, episode_mask = (1 << FRAME_BITS) - 1, (1 << EPISODE_BITS) - 1
    return code >> FRAME_BITS & episode_mask, code & frame_mask, code >> (FRAME_BITS + EPISODE_BITS)


def write_video(
    path: Path, frames: list[np.ndarray], fps: float = FPS, codec: str = "libx264", faststart: bool = False
) -> None:
    """An mp4 of the frames (yuv420p, keyframe every 5 frames so that seeking has work to do); ``faststart``
    puts the index before the frames, so a truncated file still opens and fails while decoding."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", options={"movflags": "faststart"} if faststart else {}) as container:
        stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1001), options={"g": "5"})
        stream.width, stream.height, stream.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def expected_state(episode: int, frame: int) -> list[float]:
    """The state row the generated datasets hold: [episode, frame, a smooth joint]."""
    return [float(episode), float(frame), float(np.sin(0.1 * frame + episode))]


def expected_action(episode: int, frame: int) -> list[float]:
    """The action row the generated datasets hold."""
    return [float(np.cos(0.1 * frame + episode)), float(frame % 2)]


def _info(version: str, lengths: list[int], video_path: str, image_key: str | None) -> dict:
    """``meta/info.json`` as LeRobot writes it (the fields the reader looks at, and a few it ignores)."""
    features = {
        "observation.state": {"dtype": "float32", "shape": [3], "names": ["ep", "frame", "joint"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["joint_cmd", "gripper_cmd"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    for key in CAMERA_KEYS:
        features[key] = {
            "dtype": "video",
            "shape": [HEIGHT, WIDTH, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.fps": FPS, "video.height": HEIGHT, "video.width": WIDTH, "video.pix_fmt": "yuv420p"},
        }
    if image_key:
        features[image_key] = {"dtype": "image", "shape": [HEIGHT, WIDTH, 3], "names": ["height", "width", "channels"]}
    data_path = (
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        if version.startswith("v2")
        else "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    )
    return {
        "codebase_version": version,
        "robot_type": "test",
        "fps": FPS,
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "chunks_size": 1000,
        "data_path": data_path,
        "video_path": video_path,
        "features": features,
    }


def _rows(episode: int, length: int, start: int, image_key: str | None):
    """The parquet rows of one episode (timestamps float32, as LeRobot stores them)."""
    import pyarrow as pa

    cols = {
        "observation.state": pa.array([expected_state(episode, f) for f in range(length)], pa.list_(pa.float32())),
        "action": pa.array([expected_action(episode, f) for f in range(length)], pa.list_(pa.float32())),
        "timestamp": pa.array(np.arange(length, dtype=np.float32) / np.float32(FPS), pa.float32()),
        "frame_index": pa.array(np.arange(length), pa.int64()),
        "episode_index": pa.array(np.full(length, episode), pa.int64()),
        "index": pa.array(np.arange(start, start + length), pa.int64()),
        "task_index": pa.array(np.zeros(length, dtype=np.int64), pa.int64()),
    }
    if image_key:
        cols[image_key] = pa.array(
            [{"bytes": _png(frame_pixels(episode, f, 3)), "path": f"frame_{f:06d}.png"} for f in range(length)],
            pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
        )
    return pa.table(cols)


def _png(img: np.ndarray) -> bytes:
    """PNG bytes of an image (how LeRobot embeds image features in parquet)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def write_dataset(
    root: Path,
    version: str = "v2.1",
    lengths: list[int] | None = None,
    codec: str = "libx264",
    video_path: str | None = None,
    image_key: str | None = None,
) -> Path:
    """A LeRobot dataset at ``root`` with two video cameras (and one image feature if ``image_key``).

    v2.1: one parquet and one mp4 per camera per episode. v3.0: episodes 0..n-2 share data file 0 and
    video file 0 of each camera, the last episode is in file 1 of each; ``meta/episodes`` gives the spans.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    lengths = lengths or EPISODE_LENGTHS
    v2 = version.startswith("v2")
    video_path = video_path or (
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        if v2
        else "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(_info(version, lengths, video_path, image_key), indent=1))
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
    tables = [_rows(e, n, int(s), image_key) for e, (n, s) in enumerate(zip(lengths, starts))]
    if v2:
        for e, table in enumerate(tables):
            (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
            pq.write_table(table, root / "data" / "chunk-000" / f"episode_{e:06d}.parquet")
            for c, key in enumerate(CAMERA_KEYS):
                frames = [frame_pixels(e, f, c) for f in range(lengths[e])]
                write_video(root / video_path.format(episode_chunk=0, video_key=key, episode_index=e), frames, codec=codec)
        return root
    files = [list(range(len(lengths) - 1)), [len(lengths) - 1]]
    (root / "data" / "chunk-000").mkdir(parents=True)
    episodes_meta: dict[str, list] = {"episode_index": [], "length": [], "dataset_from_index": [], "dataset_to_index": []}
    for file_index, eps in enumerate(files):
        pq.write_table(pa.concat_tables([tables[e] for e in eps]), root / "data" / "chunk-000" / f"file-{file_index:03d}.parquet")
    for c, key in enumerate(CAMERA_KEYS):
        for field in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            episodes_meta[f"videos/{key}/{field}"] = []
        for file_index, eps in enumerate(files):
            frames, offset = [], 0
            for e in eps:
                frames += [frame_pixels(e, f, c) for f in range(lengths[e])]
                episodes_meta[f"videos/{key}/chunk_index"].append(0)
                episodes_meta[f"videos/{key}/file_index"].append(file_index)
                episodes_meta[f"videos/{key}/from_timestamp"].append(offset / FPS)
                episodes_meta[f"videos/{key}/to_timestamp"].append((offset + lengths[e]) / FPS)
                offset += lengths[e]
            write_video(root / video_path.format(video_key=key, chunk_index=0, file_index=file_index), frames, codec=codec)
    for e, n in enumerate(lengths):
        episodes_meta["episode_index"].append(e)
        episodes_meta["length"].append(n)
        episodes_meta["dataset_from_index"].append(int(starts[e]))
        episodes_meta["dataset_to_index"].append(int(starts[e] + n))
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(episodes_meta), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return root
