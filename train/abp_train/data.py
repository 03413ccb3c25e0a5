"""Dataset readers: every source becomes a list of :class:`Episode` (state, action, images, extras per step).

Supported sources (``load_episodes`` picks the reader from the directory's content):

- ABPolicy/ACT HDF5 episodes: ``*.hdf5``/``*.h5`` files with ``/action`` [T, D], ``/observations/qpos``
  [T, S] and ``/observations/images/<camera>``: JPEG bytes per step (variable-length uint8, or a padded
  [T, L] uint8 array, as ACT's recorder writes them) or raw [T, H, W, 3] uint8 frames.
- LeRobot v2.x / v3.0 datasets, with their camera videos: :mod:`abp_train.lerobot`.
- The simulator's recordings (format spec in train/README.md): ``meta.json`` plus ``episode_*.csv`` or
  ``episode_*.npz``.
- Plain numpy episodes such as ``shared/data/g1_arm_real``: ``episode_NNN_state.npy`` and
  ``episode_NNN_action.npy``, [T, dim] each.

The episode types (:class:`Episode`, :class:`EpisodeSet`, :class:`DatasetError`) and :func:`decode_image`
live in :mod:`abp_train.episode` and are importable from here as before. h5py, pyarrow, PyAV and Pillow
are imported only by the readers that need them.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Callable

import numpy as np

from .episode import DatasetError, Episode, EpisodeSet, decode_image
from .lerobot import load_lerobot

__all__ = [
    "DatasetError",
    "Episode",
    "EpisodeSet",
    "LOADERS",
    "decode_image",
    "detect_format",
    "load_episodes",
    "load_hdf5_dir",
    "load_lerobot",
    "load_npy_dir",
    "load_sim_recordings",
    "parse_columns",
    "read_hdf5_episode",
]

#: ``meta.json`` ``format`` value of the simulator's recordings.
SIM_FORMAT = "abp-sim-episodes"
#: The simulator recording format version this reader understands.
SIM_FORMAT_VERSION = 1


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


def load_episodes(
    path: Path,
    fmt: str = "auto",
    image_size: tuple[int, int] | None = None,
    cameras: list[str] | None = None,
) -> EpisodeSet:
    """Episodes of a dataset directory; ``fmt`` is one of LOADERS or ``auto`` (detect from the layout).

    ``image_size`` (W, H) and ``cameras`` bound what the LeRobot reader decodes: its video frames are
    decoded at load time, so they are resized there and unused cameras are skipped. The other readers keep
    encoded frames, which training decodes and resizes per batch; they read every camera and
    :meth:`EpisodeSet.select_observations` picks the observed ones.
    """
    kind = detect_format(path) if fmt == "auto" else fmt
    if kind not in LOADERS:
        raise DatasetError(f"unknown dataset format {fmt!r}; expected auto or one of {sorted(LOADERS)}")
    if kind == "lerobot":
        return load_lerobot(Path(path), image_size=image_size, cameras=cameras)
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
