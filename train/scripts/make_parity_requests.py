#!/usr/bin/env python3
"""Write a package's parity requests: observations taken from the recording it was trained on.

``make_parity_requests.py --data DIR --package PKG`` writes ``PKG/parity_requests.json`` (and, for a
policy with cameras, one PNG per camera and request in ``PKG/parity_images/``, the decoded recorded frame
at the policy's size) for the observations of ``OBSERVATIONS``: dynamic and static episodes, the start of
an episode (history padded with its first state), approach, grasp and lift, one request with K = 3 Euler
steps, and seeds up to 2^63 + 5. Each request names its ``source`` (episode and step). ``--flat`` takes
the same episode numbers from a recording of one variant (``episode_NNNNNN``, no d/s prefix). An episode
the recording lacks (the recorder keeps successes only) is replaced by the nearest recorded one.

Then ``python -m abp_train.sample --checkpoint CKPT --requests PKG/parity_requests.json --out
PKG/parity_expected.json`` records what the PyTorch sampler answers, which the package must reproduce
(train/tests/test_turntable_package.py in ONNX Runtime, tests/tests/turntable_parity.rs through abp-server).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from abp_train.data import decode_image, load_episodes  # noqa: E402
from abp_train.package import PolicySpec  # noqa: E402
from abp_train.targets import history_indices  # noqa: E402

#: (episode, step, seed, Euler steps or None for the policy's default).
OBSERVATIONS = [
    ("episode_d000000", 0, 1, None),
    ("episode_d000003", 20, 42, None),
    ("episode_d000007", 45, 7, None),
    ("episode_d000150", 70, 123456789, None),
    ("episode_s000010", 10, 99, 3),
    ("episode_s000199", 60, 2**63 + 5, None),
]
#: Sub-directory of the package with the requests' frames.
IMAGE_DIR = "parity_images"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the recording directory the policy was trained on")
    parser.add_argument("--package", type=Path, required=True, help="the exported package (requests go here)")
    parser.add_argument(
        "--flat",
        action="store_true",
        help="the recording is one folder of episode_NNNNNN, one variant (the MuJoCo world's dynamic lifts): "
        "the same episode numbers and steps without the d/s prefix",
    )
    args = parser.parse_args(argv)
    spec = PolicySpec.read(args.package)
    episodes = {ep.name: ep for ep in load_episodes(args.data).episodes}
    cameras = [c["name"] for c in spec.cameras]
    if cameras:
        (args.package / IMAGE_DIR).mkdir(exist_ok=True)
    requests = []
    for k, (name, step, seed, steps) in enumerate(OBSERVATIONS):
        if args.flat:
            name = "episode_" + name.removeprefix("episode_")[1:]
        ep = episodes.get(name)
        if ep is None:
            # The recorder writes successes only, so an episode number can be missing: take the nearest
            # recorded one of the same variant, the later on a tie (the request's `source` names it).
            stem, number = name[:-6], int(name[-6:])
            same = [n for n in episodes if n.startswith(stem) and len(n) == len(name) and n[-6:].isdigit()]
            if same:
                name = min(same, key=lambda n: (abs(int(n[-6:]) - number), -int(n[-6:])))
            ep = episodes.get(name)
        if ep is None or step >= len(ep):
            print(f"error: {args.data} has no {name} step {step}", file=sys.stderr)
            return 2
        req: dict = {
            "source": f"{name} step {step}",
            "state": ep.state[history_indices(step, spec.state_history)].tolist(),
            "seed": seed,
        }
        if spec.extras:
            req["extras"] = {e["name"]: ep.extras[e["name"]][step].tolist() for e in spec.extras}
        if cameras:
            files = []
            for cam in spec.cameras:
                pixels = decode_image(ep.images[cam["name"]][step], (cam["width"], cam["height"]))
                file = f"{IMAGE_DIR}/{k}.{cam['name']}.png"
                Image.fromarray(pixels, "RGB").save(args.package / file)
                files.append(file)
            req["image_files"] = files
        if steps is not None:
            req["steps"] = steps
        requests.append(req)
    (args.package / "parity_requests.json").write_text(json.dumps({"requests": requests}, indent=1) + "\n")
    print(f"{len(requests)} requests written to {args.package / 'parity_requests.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
