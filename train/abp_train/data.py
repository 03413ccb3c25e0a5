"""Dataset readers: every source becomes a list of :class:`Episode` (state, action, images, extras per step).

Supported sources (``load_episodes`` picks the reader from the directory's content):

- ABPolicy/ACT HDF5 episodes: ``*.hdf5``/``*.h5`` files with ``/action`` [T, D], ``/observations/qpos``
  [T, S] and ``/observations/images/<camera>``: JPEG bytes per step (variable-length uint8, or a padded
  [T, L] uint8 array, as ACT's recorder writes them) or raw [T, H, W, 3] uint8 frames.
- LeRobot v2.x / v3.0 parquet datasets: ``meta/info.json`` plus ``data/chunk-*/*.parquet``; v2 has one
  file per episode, v3 concatenates episodes in files; either way rows are grouped by ``episode_index``
  and ordered by ``frame_index``. State and action come from the ``observation.state`` and ``action``
  columns (list columns or one scalar column per dimension); names from ``info.json`` where present.
- The simulator's recordings (format spec in train/README.md): ``meta.json`` plus ``episode_*.csv`` or
  ``episode_*.npz``.
- Plain numpy episodes such as ``shared/data/g1_arm_real``: ``episode_NNN_state.npy`` and
  ``episode_NNN_action.npy``, [T, dim] each.

h5py, pyarrow and Pillow are imported only by the readers that need them.
"""

from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

#: ``meta.json`` ``format`` value of the simulator's recordings.
SIM_FORMAT = "abp-sim-episodes"
#: The simulator recording format version this reader understands.
SIM_FORMAT_VERSION = 1
#: LeRobot column names of the state and the action.
LEROBOT_STATE_KEY = "observation.state"
LEROBOT_ACTION_KEY = "action"


class DatasetError(ValueError):
    """A dataset file or directory that cannot be read as an episode source; the message says why."""


@dataclass
class Episode:
    """One demonstration: T steps of state [T, S] and action [T, D], aligned step by step.

    ``images`` maps camera name to a per-step sequence (JPEG bytes or [H, W, 3] uint8 arrays);
    ``extras`` maps extra observation name to a [T, ...] float array.
    """

    state: np.ndarray
    action: np.ndarray
    images: dict[str, list] = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        self.state = np.asarray(self.state, dtype=np.float64)
        self.action = np.asarray(self.action, dtype=np.float64)
        if self.state.ndim != 2 or self.action.ndim != 2:
            raise DatasetError(
                f"episode {self.name!r}: state and action must be [T, dim], got {self.state.shape}"
                f" and {self.action.shape}"
            )
        steps = len(self.action)
        if steps == 0:
            raise DatasetError(f"episode {self.name!r} is empty")
        if len(self.state) != steps:
            raise DatasetError(
                f"episode {self.name!r}: {len(self.state)} states but {steps} actions"
            )
        for cam, frames in self.images.items():
            if len(frames) != steps:
                raise DatasetError(
                    f"episode {self.name!r}: camera {cam!r} has {len(frames)} frames, expected {steps}"
                )
        for key, value in list(self.extras.items()):
            value = np.asarray(value, dtype=np.float64)
            if len(value) != steps:
                raise DatasetError(
                    f"episode {self.name!r}: extra {key!r} has {len(value)} steps, expected {steps}"
                )
            self.extras[key] = value
        for what, arr in [("state", self.state), ("action", self.action), *self.extras.items()]:
            if not np.all(np.isfinite(arr)):
                raise DatasetError(f"episode {self.name!r}: {what} has NaN or Inf values")

    def __len__(self) -> int:
        return len(self.action)

    @property
    def state_dim(self) -> int:
        """Width of the state vector."""
        return self.state.shape[1]

    @property
    def action_dim(self) -> int:
        """Width of the action vector."""
        return self.action.shape[1]


@dataclass
class EpisodeSet:
    """Episodes of one source with the names the source gives (empty lists where it has none)."""

    episodes: list[Episode]
    state_names: list[str] = field(default_factory=list)
    action_names: list[str] = field(default_factory=list)
    rate_hz: float | None = None

    def __post_init__(self) -> None:
        if not self.episodes:
            raise DatasetError("no episodes found")
        first = self.episodes[0]
        for ep in self.episodes:
            if ep.state_dim != first.state_dim or ep.action_dim != first.action_dim:
                raise DatasetError(
                    f"episode {ep.name!r} has state/action dims {ep.state_dim}/{ep.action_dim},"
                    f" episode {first.name!r} has {first.state_dim}/{first.action_dim}"
                )
            if set(ep.images) != set(first.images) or set(ep.extras) != set(first.extras):
                raise DatasetError(
                    f"episode {ep.name!r} has cameras/extras {sorted(ep.images)}/{sorted(ep.extras)},"
                    f" episode {first.name!r} has {sorted(first.images)}/{sorted(first.extras)}"
                )

    @property
    def cameras(self) -> list[str]:
        """Camera names, sorted (the order of the encoder's ``images`` input)."""
        return sorted(self.episodes[0].images)

    @property
    def extras(self) -> dict[str, tuple[int, ...]]:
        """Extra observation names (sorted) and their per-step shapes."""
        first = self.episodes[0]
        return {k: tuple(first.extras[k].shape[1:]) for k in sorted(first.extras)}

    def select_observations(self, cameras: list[str] | None, extras: list[str] | None) -> "EpisodeSet":
        """A copy that keeps only the named cameras and extras (``None`` keeps all of them).

        A policy must not see what the robot will not have at run time: the simulator records the block's
        true pose as an extra, and a vision policy is trained with ``extras = []`` so pixels and joint state
        are all it gets. A name the recording lacks is an error, not an empty selection.
        """
        for what, wanted, have in [("camera", cameras, self.cameras), ("extra", extras, list(self.extras))]:
            missing = sorted(set(wanted or []) - set(have))
            if missing:
                raise DatasetError(f"{what}s {missing} are not in the recording (it has {sorted(have)})")
        keep_cams = set(self.cameras if cameras is None else cameras)
        keep_extras = set(self.extras if extras is None else extras)
        episodes = [
            Episode(
                ep.state,
                ep.action,
                {k: v for k, v in ep.images.items() if k in keep_cams},
                {k: v for k, v in ep.extras.items() if k in keep_extras},
                ep.name,
            )
            for ep in self.episodes
        ]
        return EpisodeSet(episodes, self.state_names, self.action_names, self.rate_hz)

    def select_columns(self, state_cols: slice | None, action_cols: slice | None) -> "EpisodeSet":
        """A copy restricted to the given state and action column ranges (names follow)."""
        st = state_cols or slice(None)
        ac = action_cols or slice(None)
        episodes = [
            Episode(ep.state[:, st], ep.action[:, ac], ep.images, ep.extras, ep.name)
            for ep in self.episodes
        ]
        return EpisodeSet(
            episodes,
            list(self.state_names[st]) if self.state_names else [],
            list(self.action_names[ac]) if self.action_names else [],
            self.rate_hz,
        )


def decode_image(frame, size: tuple[int, int] | None = None) -> np.ndarray:
    """A frame (JPEG/PNG bytes or an [H, W, 3] uint8 array) as [H, W, 3] uint8, resized to (W, H) if given."""
    from PIL import Image

    if isinstance(frame, np.ndarray) and frame.ndim == 3:
        img = Image.fromarray(frame.astype(np.uint8))
    else:
        data = frame.tobytes() if isinstance(frame, np.ndarray) else bytes(frame)
        try:
            img = Image.open(io.BytesIO(data))
            img.load()
        except Exception as err:  # PIL raises several unrelated types for corrupt data
            raise DatasetError(f"cannot decode image: {err}") from err
    img = img.convert("RGB")
    if size is not None and img.size != tuple(size):
        img = img.resize(tuple(size), Image.BILINEAR)
    return np.asarray(img, dtype=np.uint8)


# ---------------------------------------------------------------------------------------------- HDF5


def read_hdf5_episode(path: Path) -> Episode:
    """One ABPolicy/ACT HDF5 episode file."""
    import h5py

    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            for key in ("action", "observations/qpos"):
                if key not in f:
                    raise DatasetError(f"{path}: missing dataset /{key}")
            action = f["action"][()]
            state = f["observations/qpos"][()]
            images: dict[str, list] = {}
            if "observations/images" in f:
                for cam, dset in f["observations/images"].items():
                    images[cam] = _hdf5_frames(path, cam, dset)
    except OSError as err:
        raise DatasetError(f"{path}: not a readable HDF5 file: {err}") from err
    return Episode(state, action, images, name=path.stem)


def _hdf5_frames(path: Path, cam: str, dset) -> list:
    """Per-step frames of one camera dataset: JPEG bytes or [H, W, 3] uint8 arrays."""
    data = dset[()]
    if dset.dtype.kind == "O":  # variable-length uint8: one encoded image per step
        return [np.asarray(x, dtype=np.uint8).tobytes() for x in data]
    if data.ndim == 4 and data.shape[-1] == 3:  # raw RGB frames
        return [np.asarray(x, dtype=np.uint8) for x in data]
    if data.ndim == 2 and data.dtype == np.uint8:  # zero-padded JPEG buffers (ACT's compressed layout)
        return [bytes(row) for row in data]
    raise DatasetError(
        f"{path}: /observations/images/{cam} has shape {data.shape} dtype {dset.dtype}; expected"
        " variable-length JPEG bytes, padded [T, L] uint8 JPEG buffers or [T, H, W, 3] uint8"
    )


def load_hdf5_dir(directory: Path) -> EpisodeSet:
    """All ``*.hdf5``/``*.h5`` episodes of a directory, in file-name order."""
    files = sorted(p for p in Path(directory).iterdir() if p.suffix in (".hdf5", ".h5"))
    return EpisodeSet([read_hdf5_episode(p) for p in files])


# ------------------------------------------------------------------------------------------- LeRobot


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


def load_lerobot(root: Path) -> EpisodeSet:
    """A LeRobot v2.x or v3.0 dataset directory (state and action only; video features are not read)."""
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    files = sorted((root / "data").glob("chunk-*/*.parquet"))
    if not files:
        raise DatasetError(f"{root}: no data/chunk-*/*.parquet files")
    per_episode: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for path in files:
        table = pq.read_table(path)
        state = _lerobot_column(table, LEROBOT_STATE_KEY, path)
        action = _lerobot_column(table, LEROBOT_ACTION_KEY, path)
        rows = len(action)
        if "episode_index" in table.column_names:
            ep_idx = np.asarray(table.column("episode_index").to_pylist(), dtype=np.int64)
        else:  # v2 without the column: the file name carries the index
            m = re.search(r"episode_(\d+)", path.stem)
            if m is None:
                raise DatasetError(f"{path}: no episode_index column and no episode_NNN file name")
            ep_idx = np.full(rows, int(m.group(1)), dtype=np.int64)
        if "frame_index" in table.column_names:
            frame = np.asarray(table.column("frame_index").to_pylist(), dtype=np.int64)
        else:
            frame = np.arange(rows, dtype=np.int64)
        for e in np.unique(ep_idx):
            sel = ep_idx == e
            per_episode.setdefault(int(e), []).append((frame[sel], state[sel], action[sel]))
    episodes = []
    for e in sorted(per_episode):
        parts = per_episode[e]
        frame = np.concatenate([p[0] for p in parts])
        order = np.argsort(frame, kind="stable")
        if np.any(np.diff(frame[order]) != 1):
            raise DatasetError(f"{root}: episode {e} has missing or repeated frame_index values")
        state = np.concatenate([p[1] for p in parts])[order]
        action = np.concatenate([p[2] for p in parts])[order]
        episodes.append(Episode(state, action, name=f"episode_{e:06d}"))
    fps = info.get("fps")
    return EpisodeSet(
        episodes,
        _feature_names(info, LEROBOT_STATE_KEY),
        _feature_names(info, LEROBOT_ACTION_KEY),
        float(fps) if fps else None,
    )


# ----------------------------------------------------------------------------------------- simulator


def load_sim_recordings(directory: Path) -> EpisodeSet:
    """The simulator's recordings: ``meta.json`` plus ``episode_*.csv`` or ``episode_*.npz``.

    When ``meta.json`` lists ``cameras`` (``abp-sim record --cameras front,side``), each CSV episode's
    images are read too: camera ``c``'s frame of a step is the JPEG at byte ``frame.c.offset``, length
    ``frame.c.bytes``, of ``<episode>.c.jpgs`` beside the CSV.
    """
    directory = Path(directory)
    meta_path = directory / "meta.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{meta_path}: cannot read the recording metadata: {err}") from err
    if meta.get("format") != SIM_FORMAT or meta.get("version") != SIM_FORMAT_VERSION:
        raise DatasetError(
            f"{meta_path}: format {meta.get('format')!r} version {meta.get('version')!r};"
            f" expected {SIM_FORMAT!r} version {SIM_FORMAT_VERSION}"
        )
    state_names = list(meta["state_names"])
    action_names = list(meta["action_names"])
    extra_shapes = {e["name"]: tuple(int(s) for s in e["shape"]) for e in meta.get("extras", [])}
    cameras = [str(c["name"]) for c in meta.get("cameras", [])]
    files = sorted([*directory.glob("episode_*.csv"), *directory.glob("episode_*.npz")], key=lambda p: p.name)
    episodes = []
    for path in files:
        reader: Callable = _read_sim_csv if path.suffix == ".csv" else _read_sim_npz
        state, action, extras = reader(path, len(state_names), len(action_names), extra_shapes)
        if cameras and path.suffix != ".csv":
            raise DatasetError(f"{path}: frames are recorded beside CSV episodes only")
        images = _read_sim_frames(path, cameras) if cameras else {}
        episodes.append(Episode(state, action, images=images, extras=extras, name=path.stem))
    return EpisodeSet(episodes, state_names, action_names, float(meta.get("rate_hz", 0)) or None)


def _read_sim_frames(path: Path, cameras: list[str]) -> dict[str, list[bytes]]:
    """Each camera's JPEG bytes per step of the CSV episode ``path`` (see :func:`load_sim_recordings`)."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    index = {name: i for i, name in enumerate(header)}
    images: dict[str, list[bytes]] = {}
    for cam in cameras:
        cols = [f"frame.{cam}.offset", f"frame.{cam}.bytes"]
        missing = [c for c in cols if c not in index]
        if missing:
            raise DatasetError(f"{path}: missing columns {', '.join(missing)}")
        frames_path = path.with_name(f"{path.stem}.{cam}.jpgs")
        try:
            blob = frames_path.read_bytes()
        except OSError as err:
            raise DatasetError(f"{frames_path}: cannot read the frames of camera {cam!r}: {err}") from err
        frames = []
        for step, row in enumerate(body):
            try:
                offset, length = int(row[index[cols[0]]]), int(row[index[cols[1]]])
            except ValueError as err:
                raise DatasetError(f"{path}: step {step}: frame position is not an integer: {err}") from err
            if offset < 0 or length <= 0 or offset + length > len(blob):
                raise DatasetError(
                    f"{path}: step {step}: camera {cam!r} frame at {offset}+{length} lies outside"
                    f" {frames_path.name} ({len(blob)} bytes)"
                )
            frames.append(blob[offset : offset + length])
        images[cam] = frames
    return images


def _read_sim_csv(path: Path, state_dim: int, action_dim: int, extra_shapes: dict):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if len(rows) < 2:
        raise DatasetError(f"{path}: no data rows")
    header, body = rows[0], rows[1:]
    try:
        data = np.asarray(body, dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f"{path}: non-numeric value: {err}") from err
    if data.ndim != 2 or data.shape[1] != len(header):
        raise DatasetError(f"{path}: rows do not all have {len(header)} columns")
    index = {name: i for i, name in enumerate(header)}

    def cols(prefix: str, count: int) -> np.ndarray:
        names = [f"{prefix}.{j}" for j in range(count)]
        missing = [n for n in names if n not in index]
        if missing:
            raise DatasetError(f"{path}: missing columns {', '.join(missing)}")
        return data[:, [index[n] for n in names]]

    state = cols("state", state_dim)
    action = cols("action", action_dim)
    extras = {
        name: cols(f"extra.{name}", int(np.prod(shape))).reshape(len(data), *shape)
        for name, shape in extra_shapes.items()
    }
    return state, action, extras


def _read_sim_npz(path: Path, state_dim: int, action_dim: int, extra_shapes: dict):
    with np.load(path) as z:
        for key in ["state", "action", *(f"extra.{n}" for n in extra_shapes)]:
            if key not in z:
                raise DatasetError(f"{path}: missing array {key!r}")
        state, action = z["state"], z["action"]
        extras = {n: z[f"extra.{n}"] for n in extra_shapes}
    if state.shape[1:] != (state_dim,) or action.shape[1:] != (action_dim,):
        raise DatasetError(
            f"{path}: state/action shapes {state.shape}/{action.shape} do not match meta.json"
            f" ({state_dim}/{action_dim} columns)"
        )
    for n, shape in extra_shapes.items():
        if extras[n].shape[1:] != shape:
            raise DatasetError(f"{path}: extra {n!r} has shape {extras[n].shape}, expected [T, {shape}]")
    return state, action, extras


# ------------------------------------------------------------------------------------------ npy dirs


def load_npy_dir(directory: Path) -> EpisodeSet:
    """``episode_NNN_state.npy`` + ``episode_NNN_action.npy`` pairs (e.g. shared/data/g1_arm_real)."""
    directory = Path(directory)
    actions = sorted(directory.glob("episode_*_action.npy"))
    episodes = []
    for a_path in actions:
        s_path = a_path.with_name(a_path.name.replace("_action.npy", "_state.npy"))
        if not s_path.exists():
            raise DatasetError(f"{a_path}: no matching state file {s_path.name}")
        name = a_path.name.removesuffix("_action.npy")
        episodes.append(Episode(np.load(s_path), np.load(a_path), name=name))
    # g1_arm_real names its columns once, for action and state alike (same joints, same order).
    names_path = directory / "action_names.txt"
    names = names_path.read_text().split() if names_path.exists() else []
    first = episodes[0] if episodes else None
    state_names = names if first is not None and len(names) == first.state_dim else []
    action_names = names if first is not None and len(names) == first.action_dim else []
    return EpisodeSet(episodes, list(state_names), list(action_names))


# --------------------------------------------------------------------------------------- dispatching


def detect_format(path: Path) -> str:
    """The source kind of a path: ``hdf5``, ``lerobot``, ``sim`` or ``npy``."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: not a directory")
    if (path / "meta.json").exists():
        return "sim"
    if (path / "meta" / "info.json").exists() or any((path / "data").glob("chunk-*/*.parquet")):
        return "lerobot"
    if any(path.glob("*.hdf5")) or any(path.glob("*.h5")):
        return "hdf5"
    if any(path.glob("episode_*_action.npy")):
        return "npy"
    raise DatasetError(
        f"{path}: no known dataset layout (HDF5 episodes, LeRobot meta/info.json + data/,"
        " simulator meta.json, or episode_*_action.npy)"
    )


LOADERS: dict[str, Callable[[Path], EpisodeSet]] = {
    "hdf5": load_hdf5_dir,
    "lerobot": load_lerobot,
    "sim": load_sim_recordings,
    "npy": load_npy_dir,
}


def load_episodes(path: Path, fmt: str = "auto") -> EpisodeSet:
    """Episodes of a dataset directory; ``fmt`` is one of LOADERS or ``auto`` (detect from the layout)."""
    kind = detect_format(path) if fmt == "auto" else fmt
    if kind not in LOADERS:
        raise DatasetError(f"unknown dataset format {fmt!r}; expected auto or one of {sorted(LOADERS)}")
    return LOADERS[kind](Path(path))


def parse_columns(spec: str | None) -> slice | None:
    """``"7:14"`` -> slice(7, 14); None or ``""`` -> None (all columns)."""
    if not spec:
        return None
    parts = spec.split(":")
    if len(parts) != 2:
        raise ValueError(f"column range must look like START:END, got {spec!r}")
    start, end = (int(p) if p else None for p in parts)
    return slice(start, end)
