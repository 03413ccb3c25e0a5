"""The episode types every dataset reader returns, and the frame decoder training resizes images with.

:class:`Episode` is one demonstration (state, action, per-camera frames, extras per step);
:class:`EpisodeSet` is a source's episodes with the names it gives; :class:`DatasetError` is what every
reader raises for input it cannot read. The readers live in :mod:`abp_train.data` (HDF5, simulator, npy,
dispatching) and :mod:`abp_train.lerobot` (LeRobot parquet + videos).
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np


class DatasetError(ValueError):
    """A dataset file or directory that cannot be read as an episode source; the message says why."""


@dataclass
class Episode:
    """One demonstration: T steps of state [T, S] and action [T, D], aligned step by step.

    ``images`` maps camera name to a per-step sequence: a list of JPEG/PNG bytes or [H, W, 3] uint8
    arrays, or one [T, H, W, 3] uint8 array (decoded video frames);
    ``extras`` maps extra observation name to a [T, ...] float array.
    """

    state: np.ndarray
    action: np.ndarray
    images: dict[str, list | np.ndarray] = field(default_factory=dict)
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

