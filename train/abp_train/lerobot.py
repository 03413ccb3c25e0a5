"""LeRobot v2.x / v3.0 datasets as episodes: state and action from the parquet data, frames from the videos.

Layouts (as LeRobot writes them; ``meta/info.json``'s ``data_path`` / ``video_path`` templates win where
present):

- v2.x: ``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`` and, per video feature,
  ``videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4`` (one file per episode,
  timestamps from 0; ``episode_chunk = episode_index // chunks_size``).
- v3.0: ``data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`` with many episodes per file, and
  ``videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`` with many episodes back to back;
  ``meta/episodes/chunk-*/file-*.parquet`` gives each episode's ``videos/{video_key}/chunk_index``,
  ``file_index``, ``from_timestamp`` and ``to_timestamp`` (its span in that file).

Rows are grouped by ``episode_index`` and ordered by ``frame_index``. A row's frame is the decoded frame
whose presentation time is nearest to ``from_timestamp + timestamp`` (``from_timestamp`` = 0 in v2.x); no
frame within ``tolerance_s`` (LeRobot's default, 1e-4 s) is an error, as in LeRobot. Video features are the
``info.json`` features of ``"dtype": "video"``; features of ``"dtype": "image"`` (an image per row in the
parquet, struct {bytes, path}) are read too, as encoded bytes. Camera names: see :func:`camera_name`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .episode import DatasetError, Episode, EpisodeSet, decode_image

#: LeRobot column names of the state and the action.
LEROBOT_STATE_KEY = "observation.state"
LEROBOT_ACTION_KEY = "action"
#: LeRobot's default ``tolerance_s``: how far a row's timestamp may be from its frame's presentation time.
DEFAULT_TOLERANCE_S = 1e-4
#: Video path templates LeRobot writes when ``info.json`` has none (utils.py's DEFAULT_VIDEO_PATH for v3.0).
V2_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
#: LeRobot's default ``chunks_size`` (episodes per v2.x chunk directory).
DEFAULT_CHUNKS_SIZE = 1000
#: Feature-key prefixes dropped to name a camera, the most specific first.
CAMERA_PREFIXES = ("observation.images.", "observation.")
#: Relative difference allowed between a video stream's frame rate and ``info.json``'s ``fps``.
FPS_RELATIVE_TOLERANCE = 1e-3


@dataclass(frozen=True)
class CameraFeature:
    """One camera of a LeRobot dataset: its feature key, its camera name, and how it is stored."""

    key: str
    camera: str
    #: ``"video"`` (an mp4 per episode or per file) or ``"image"`` (encoded bytes in the parquet rows).
    dtype: str


@dataclass(frozen=True)
class VideoSpan:
    """Where one episode's frames of one camera are: the file, and the episode's span in it (seconds)."""

    path: Path
    from_timestamp_s: float
    #: End of the episode's span (exclusive); None where the file holds only this episode (v2.x).
    to_timestamp_s: float | None


def camera_name(key: str) -> str:
    """The camera name of a LeRobot feature key: ``observation.images.front`` -> ``front``.

    The first matching prefix of :data:`CAMERA_PREFIXES` is dropped (``observation.image`` -> ``image``),
    a key with neither prefix is kept whole. The name is what ``cameras = [...]`` selects and what the
    model package's ``policy.json`` lists, so a robot's camera is named as it was at recording time.
    """
    for prefix in CAMERA_PREFIXES:
        if key.startswith(prefix) and len(key) > len(prefix):
            return key[len(prefix) :]
    return key


def camera_features(info: dict) -> list[CameraFeature]:
    """The video and image features of ``info.json``, sorted by camera name; two keys naming one camera is
    an error (they would be the same input of the model)."""
    by_name: dict[str, CameraFeature] = {}
    for key, feature in info.get("features", {}).items():
        dtype = feature.get("dtype") if isinstance(feature, dict) else None
        if dtype not in ("video", "image"):
            continue
        cam = CameraFeature(key, camera_name(key), dtype)
        if cam.camera in by_name:
            raise DatasetError(
                f"features {by_name[cam.camera].key!r} and {key!r} both map to camera {cam.camera!r}"
            )
        by_name[cam.camera] = cam
    return [by_name[name] for name in sorted(by_name)]


def read_video_frames(
    path: Path,
    timestamps_s: np.ndarray,
    tolerance_s: float = DEFAULT_TOLERANCE_S,
    size: tuple[int, int] | None = None,
    fps: float | None = None,
    where: str = "",
) -> np.ndarray:
    """The frames of a video nearest to the given presentation times, as [len(timestamps_s), H, W, 3] uint8.

    Decodes sequentially with PyAV from the keyframe before the first time to the frame at or after the
    last one, holding only the frames it returns (resized to ``size`` = (W, H) by :func:`decode_image` as
    they are decoded, so memory is bounded by the output). A time with no frame within ``tolerance_s``, a
    stream whose rate differs from ``fps``, and any file PyAV cannot read raise :class:`DatasetError`
    naming ``where`` (the episode and camera) and the file.
    """
    import av

    where = f"{where}: " if where else ""
    path = Path(path)
    query = np.asarray(timestamps_s, dtype=np.float64)
    if query.ndim != 1 or len(query) == 0:
        raise DatasetError(f"{where}no timestamps to read from {path}")
    if not path.is_file():
        raise DatasetError(f"{where}video file {path} is missing")
    order = np.argsort(query, kind="stable")
    frames: list[np.ndarray | None] = [None] * len(query)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{where}{path} has no video stream")
            stream = container.streams.video[0]
            rate = stream.average_rate or stream.base_rate
            if fps is not None and rate is not None and abs(float(rate) - fps) > FPS_RELATIVE_TOLERANCE * fps:
                raise DatasetError(f"{where}{path} runs at {float(rate):g} fps, the dataset at {fps:g} fps")
            first_s = float(query[order[0]])
            if first_s > 0:  # v3.0: the episode starts inside a shared file; LeRobot seeks the same way
                container.seek(int(first_s / stream.time_base) - 1, stream=stream, backward=True, any_frame=False)
            k = 0  # next query (in time order) without a frame
            prev: tuple[float, object] | None = None  # the last decoded frame before the pending query
            decoded, last_s = 0, None
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t_s = float(frame.pts * stream.time_base)
                decoded, last_s = decoded + 1, t_s
                while k < len(query) and query[order[k]] <= t_s:
                    q = float(query[order[k]])
                    near_s, near = prev if prev is not None and q - prev[0] < t_s - q else (t_s, frame)
                    frames[order[k]] = _take(near, near_s, q, tolerance_s, size, path, where)
                    k += 1
                if k == len(query):
                    break
                prev = (t_s, frame)
            if k < len(query):  # times after the last frame: the last frame is the nearest
                if prev is None or float(query[order[-1]]) - prev[0] > tolerance_s:
                    ends = f"ends at {last_s:.6f} s after {decoded} decoded frames" if decoded else "has no frames"
                    raise DatasetError(
                        f"{where}{path} {ends}, but the rows need frames from {first_s:.6f} to"
                        f" {float(query.max()):.6f} s (fewer frames than rows, or timestamps past the video)"
                    )
                for j in order[k:]:
                    frames[j] = _take(prev[1], prev[0], float(query[j]), tolerance_s, size, path, where)
    except av.error.FFmpegError as err:
        raise DatasetError(f"{where}cannot decode video {path}: {err}") from err
    return np.stack(frames)


def _take(frame, frame_s: float, query_s: float, tolerance_s: float, size, path: Path, where: str) -> np.ndarray:
    """The frame as [H, W, 3] uint8 (resized to ``size``) if it lies within tolerance of the query time."""
    if abs(frame_s - query_s) > tolerance_s:
        raise DatasetError(
            f"{where}no frame of {path} within {tolerance_s:g} s of timestamp {query_s:.6f} s (nearest frame"
            f" at {frame_s:.6f} s): the rows' timestamps do not match the video's frames"
        )
    return decode_image(frame.to_ndarray(format="rgb24"), size)


def load_lerobot(
    root: Path,
    image_size: tuple[int, int] | None = None,
    cameras: list[str] | None = None,
    tolerance_s: float = DEFAULT_TOLERANCE_S,
) -> EpisodeSet:
    """A LeRobot v2.x or v3.0 dataset directory: state, action and every camera's frame per step.

    Video frames are decoded here, once, and resized to ``image_size`` = (W, H) when it is given (give the
    model's camera size: a realistic dataset at its recorded resolution would not fit in memory); without
    it they keep their recorded size and training resizes them per batch. ``cameras`` limits which
    cameras are read (None: all, []: none, a state-only policy decodes no video); a name the dataset lacks
    is an error. Image features stay encoded bytes, decoded and resized per batch like JPEG frames.
    """
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text()) if info_path.exists() else {}
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{info_path}: not readable JSON: {err}") from err
    features = camera_features(info)
    if cameras is not None:
        missing = sorted(set(cameras) - {f.camera for f in features})
        if missing:
            raise DatasetError(
                f"{root}: cameras {missing} are not in the dataset (it has {[f.camera for f in features]})"
            )
        features = [f for f in features if f.camera in cameras]
    videos = [f for f in features if f.dtype == "video"]
    images = [f for f in features if f.dtype == "image"]
    files = sorted((root / "data").glob("chunk-*/*.parquet"))
    if not files:
        raise DatasetError(f"{root}: no data/chunk-*/*.parquet files")
    per_episode: dict[int, list[dict]] = {}
    for path in files:
        table = pq.read_table(path)
        for e, part in _rows_by_episode(table, path, images, need_timestamps=bool(videos)).items():
            per_episode.setdefault(e, []).append(part)
    fps = float(info["fps"]) if info.get("fps") else None
    if videos and fps is None:
        raise DatasetError(f"{info_path}: no fps (needed to check the videos' frame rate)")
    spans = _video_spans(root, info, videos, sorted(per_episode))
    episodes = []
    for e in sorted(per_episode):
        parts = per_episode[e]
        frame = np.concatenate([p["frame"] for p in parts])
        order = np.argsort(frame, kind="stable")
        if np.any(np.diff(frame[order]) != 1):
            raise DatasetError(f"{root}: episode {e} has missing or repeated frame_index values")
        state = np.concatenate([p["state"] for p in parts])[order]
        action = np.concatenate([p["action"] for p in parts])[order]
        frames: dict[str, list | np.ndarray] = {}
        for cam in images:
            flat = [b for p in parts for b in p["images"][cam.camera]]
            frames[cam.camera] = [flat[i] for i in order]
        if videos:
            timestamps = np.concatenate([p["timestamp"] for p in parts])[order]
            for cam in videos:
                frames[cam.camera] = _episode_video(
                    root, e, cam, spans[(e, cam.key)], timestamps, tolerance_s, image_size, fps
                )
        episodes.append(Episode(state, action, frames, name=f"episode_{e:06d}"))
    return EpisodeSet(
        episodes,
        _feature_names(info, LEROBOT_STATE_KEY),
        _feature_names(info, LEROBOT_ACTION_KEY),
        fps,
    )


def _episode_video(
    root: Path,
    episode: int,
    cam: CameraFeature,
    span: VideoSpan,
    timestamps: np.ndarray,
    tolerance_s: float,
    image_size: tuple[int, int] | None,
    fps: float,
) -> np.ndarray:
    """One episode's frames of one video camera, after checking its timestamps lie in the episode's span."""
    where = f"{root}: episode {episode} camera {cam.camera!r} ({cam.key})"
    low, high = float(timestamps.min()), float(timestamps.max())
    duration_s = None if span.to_timestamp_s is None else span.to_timestamp_s - span.from_timestamp_s
    if low < -tolerance_s or (duration_s is not None and high >= duration_s):
        extent = "[0, ...)" if duration_s is None else f"[0, {duration_s:.6f})"
        raise DatasetError(
            f"{where}: row timestamps [{low:.6f}, {high:.6f}] s fall outside the episode's span {extent} s"
            f" in {span.path}"
        )
    return read_video_frames(span.path, span.from_timestamp_s + timestamps, tolerance_s, image_size, fps, where)


def _rows_by_episode(table, path: Path, images: list[CameraFeature], need_timestamps: bool) -> dict[int, dict]:
    """The rows of one parquet file split by episode: frame index, state, action, timestamp, image bytes."""
    state = _lerobot_column(table, LEROBOT_STATE_KEY, path)
    action = _lerobot_column(table, LEROBOT_ACTION_KEY, path)
    rows = len(action)
    names = table.column_names
    if "episode_index" in names:
        ep_idx = np.asarray(table.column("episode_index").to_pylist(), dtype=np.int64)
    else:  # v2 without the column: the file name carries the index
        m = re.search(r"episode_(\d+)", path.stem)
        if m is None:
            raise DatasetError(f"{path}: no episode_index column and no episode_NNN file name")
        ep_idx = np.full(rows, int(m.group(1)), dtype=np.int64)
    if "frame_index" in names:
        frame = np.asarray(table.column("frame_index").to_pylist(), dtype=np.int64)
    else:
        frame = np.arange(rows, dtype=np.int64)
    timestamp = None
    if need_timestamps:
        if "timestamp" not in names:
            raise DatasetError(f"{path}: no timestamp column (needed to find each row's video frame)")
        timestamp = np.asarray(table.column("timestamp").to_pylist(), dtype=np.float64)
    image_bytes = {cam.camera: _image_column(table, cam.key, path) for cam in images}
    out = {}
    for e in np.unique(ep_idx):
        sel = ep_idx == e
        rows_e = np.flatnonzero(sel)
        out[int(e)] = {
            "frame": frame[sel],
            "state": state[sel],
            "action": action[sel],
            "timestamp": None if timestamp is None else timestamp[sel],
            "images": {c: [b[i] for i in rows_e] for c, b in image_bytes.items()},
        }
    return out


def _image_column(table, key: str, path: Path) -> list[bytes]:
    """The encoded image of every row of an image feature (a struct {bytes, path} column)."""
    if key not in table.column_names:
        raise DatasetError(f"{path}: no column {key!r} for the image feature")
    out = []
    for row, cell in enumerate(table.column(key).to_pylist()):
        data = cell.get("bytes") if isinstance(cell, dict) else None
        if not data:
            raise DatasetError(f"{path}: row {row} of image feature {key!r} has no embedded bytes")
        out.append(data)
    return out


def _video_spans(root: Path, info: dict, videos: list[CameraFeature], episodes: list[int]) -> dict:
    """Every (episode, video key)'s :class:`VideoSpan`, from the v3.0 episodes metadata or the v2.x layout."""
    if not videos:
        return {}
    template = info.get("video_path")
    if _is_v3(root, info):
        return _v3_video_spans(root, template or V3_VIDEO_PATH, videos, episodes)
    chunks_size = int(info.get("chunks_size") or DEFAULT_CHUNKS_SIZE)
    return {
        (e, cam.key): VideoSpan(
            root / (template or V2_VIDEO_PATH).format(
                episode_chunk=e // chunks_size, video_key=cam.key, episode_index=e
            ),
            0.0,
            None,
        )
        for e in episodes
        for cam in videos
    }


def _is_v3(root: Path, info: dict) -> bool:
    """Whether a dataset has the v3.0 layout (``codebase_version``, else the episodes metadata files)."""
    version = str(info.get("codebase_version", ""))
    if version:
        return not version.startswith("v2")
    return any((root / "meta" / "episodes").glob("chunk-*/*.parquet"))


def _v3_video_spans(root: Path, template: str, videos: list[CameraFeature], episodes: list[int]) -> dict:
    """The v3.0 spans: each episode's file and [from, to) timestamps per video key, from meta/episodes."""
    import pyarrow.parquet as pq

    files = sorted((root / "meta" / "episodes").glob("chunk-*/*.parquet"))
    if not files:
        raise DatasetError(f"{root}: v3.0 dataset with videos but no meta/episodes/chunk-*/*.parquet")
    fields = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
    spans = {}
    for path in files:
        names = pq.ParquetFile(path).schema_arrow.names
        wanted = ["episode_index"] + [f"videos/{cam.key}/{f}" for cam in videos for f in fields]
        missing = [c for c in wanted if c not in names]
        if missing:
            raise DatasetError(f"{path}: missing columns {missing}")
        cols = pq.read_table(path, columns=wanted).to_pydict()
        for row, e in enumerate(cols["episode_index"]):
            for cam in videos:
                chunk, file, start, end = (cols[f"videos/{cam.key}/{f}"][row] for f in fields)
                spans[(int(e), cam.key)] = VideoSpan(
                    root / template.format(video_key=cam.key, chunk_index=int(chunk), file_index=int(file)),
                    float(start),
                    float(end),
                )
    lacking = sorted({e for e in episodes for cam in videos if (e, cam.key) not in spans})
    if lacking:
        raise DatasetError(f"{root}: episodes {lacking} have data rows but no entry in meta/episodes")
    return spans


def _feature_names(info: dict, key: str) -> list[str]:
    """The per-dimension names of a LeRobot feature (``names`` is a list or a dict of one list)."""
    names = info.get("features", {}).get(key, {}).get("names")
    if isinstance(names, dict):
        lists = [v for v in names.values() if isinstance(v, list)]
        names = lists[0] if len(lists) == 1 else None
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return list(names)
    return []


def _lerobot_column(table, key: str, path: Path) -> np.ndarray:
    """A [rows, dim] float array from a list column ``key`` or scalar columns ``key.0``.. / ``key_0``.."""
    names = table.column_names
    if key in names:
        col = table.column(key).to_pylist()
        arr = np.asarray(col, dtype=np.float64)
        return arr[:, None] if arr.ndim == 1 else arr
    pattern = re.compile(re.escape(key) + r"[._](\d+)$")
    scalar = sorted(
        ((int(m.group(1)), n) for n in names if (m := pattern.match(n))), key=lambda x: x[0]
    )
    if not scalar:
        raise DatasetError(f"{path}: no column {key!r} (columns: {', '.join(names)})")
    return np.stack([np.asarray(table.column(n).to_pylist(), dtype=np.float64) for _, n in scalar], 1)
