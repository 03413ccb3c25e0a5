"""Write the simulator's recordings as a LeRobot v3.0 dataset, with LeRobot's own ``LeRobotDataset`` API.

``python -m abp_train.lerobot_dataset --recordings DIR --out DATASET`` reads ``abp-sim record`` episodes
(``meta.json`` + ``episode_*.csv`` + frames, :func:`abp_train.data.load_sim_recordings`) and writes them
with ``LeRobotDataset.create`` + ``add_frame`` + ``save_episode`` + ``finalize`` (pip ``lerobot`` 0.4.4,
``make venv-lerobot``), so the dataset is exactly what LeRobot's recording writes and LeRobot's training
reads: ``observation.state`` and ``action`` (float32, the recording's names), one
``observation.images.<camera>`` per recorded camera (the decoded JPEG, [H, W, 3] uint8), and one task
string per episode. ``--images`` stores the frames as PNG images in the parquet rows instead of video
(LeRobot's ``use_videos=False``). Why: a LeRobot user's policy is trained on a LeRobot dataset, and the
serving experiment (issue 30 item 3) needs one that holds the same episodes our own trainer sees.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .data import load_sim_recordings
from .episode import DatasetError, EpisodeSet, decode_image

#: The task string every episode gets (LeRobot keeps one per episode, ``meta/tasks.parquet``).
DEFAULT_TASK = "pick the block up from the turntable"
#: LeRobot's feature key prefix of a camera.
IMAGE_PREFIX = "observation.images."
#: LeRobot's video codec for the datasets written here (``LeRobotDataset.create``'s ``vcodec``).
DEFAULT_VCODEC = "libsvtav1"


def features(episodes: EpisodeSet, video: bool) -> dict:
    """LeRobot feature descriptions of the recording: state, action and one image feature per camera."""
    first = episodes.episodes[0]
    out = {
        "observation.state": {
            "dtype": "float32",
            "shape": (first.state_dim,),
            "names": list(episodes.state_names),
        },
        "action": {"dtype": "float32", "shape": (first.action_dim,), "names": list(episodes.action_names)},
    }
    for cam in episodes.cameras:
        h, w, c = decode_image(first.images[cam][0]).shape
        out[IMAGE_PREFIX + cam] = {
            "dtype": "video" if video else "image",
            "shape": (h, w, c),
            "names": ["height", "width", "channels"],
        }
    return out


def write_dataset(
    episodes: EpisodeSet,
    out: Path,
    repo_id: str,
    fps: int,
    video: bool = True,
    task: str = DEFAULT_TASK,
    vcodec: str = DEFAULT_VCODEC,
):
    """Write ``episodes`` into a new LeRobot dataset at ``out`` (which must not exist) and return it.

    Each step becomes one ``add_frame`` call (state and action as float32, each camera's frame decoded
    to uint8 RGB), each episode one ``save_episode``; ``finalize`` closes the parquet writers.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not episodes.episodes:
        raise DatasetError("no episodes to write")
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=fps,
        features=features(episodes, video),
        root=out,
        robot_type="abp-sim",
        use_videos=video,
        vcodec=vcodec,
    )
    cams = episodes.cameras
    for ep in episodes.episodes:
        state = ep.state.astype(np.float32)
        action = ep.action.astype(np.float32)
        for t in range(len(ep)):
            frame = {"observation.state": state[t], "action": action[t], "task": task}
            for cam in cams:
                frame[IMAGE_PREFIX + cam] = decode_image(ep.images[cam][t])
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return ds


def main(argv: list[str] | None = None) -> int:
    """CLI: recordings in, LeRobot dataset out; a refusal is one line on stderr and exit 2."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recordings", type=Path, required=True, help="an abp-sim record output directory")
    p.add_argument("--out", type=Path, required=True, help="the dataset directory to create (must not exist)")
    p.add_argument("--repo-id", default="abp/sim-lift", help="the dataset's repo_id (a name; nothing is uploaded)")
    p.add_argument("--images", action="store_true", help="store frames as images, not video")
    p.add_argument("--task", default=DEFAULT_TASK, help="the task string of every episode")
    p.add_argument("--vcodec", default=DEFAULT_VCODEC, help=f"video codec (default {DEFAULT_VCODEC})")
    p.add_argument("--episodes", type=int, help="write only the first N episodes")
    args = p.parse_args(argv)
    if args.out.exists():
        print(f"error: {args.out} exists; LeRobot creates the dataset directory itself", file=sys.stderr)
        return 2
    try:
        episodes = load_sim_recordings(args.recordings)
        if args.episodes is not None:
            episodes = EpisodeSet(
                episodes.episodes[: args.episodes], episodes.state_names, episodes.action_names, episodes.rate_hz
            )
        if not episodes.rate_hz or float(episodes.rate_hz) != int(episodes.rate_hz):
            raise DatasetError(f"{args.recordings}: rate {episodes.rate_hz} Hz is not a whole number (LeRobot's fps)")
        ds = write_dataset(
            episodes, args.out, args.repo_id, int(episodes.rate_hz), not args.images, args.task, args.vcodec
        )
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {ds.meta.total_episodes} episodes, {ds.meta.total_frames} frames to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
