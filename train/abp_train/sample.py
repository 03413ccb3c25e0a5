"""Reference control points for server parity: what abp-server must answer for a request with a seed.

``python -m abp_train.sample (--checkpoint CKPT | --package DIR) --requests REQ.json [--out OUT.json]``

Each request is sampled exactly as the server does it (DESIGN.md "Model package"): the raw state history is
min-max normalized with policy.json's stats, extras go to the encoder as sent, z is the server's noise for
the request's seed (:func:`abp_train.noise.server_noise`), K Euler steps t_i = i / K, then the control points
are denormalized to action units. With ``--checkpoint`` the network is the PyTorch model (the parity the
issue asks for: served package == PyTorch sampler with the same noise); with ``--package`` it is the
package's ONNX graphs in ONNX Runtime.

REQ.json is ``{"requests": [{"state": [[...]] (state_history x state_dim, raw, oldest first),
"extras": {"name": [...]} (raw, shaped as policy.json says), "images": [...] (cams x 3 x H x W floats in
[0, 1], only with cameras) or "image_files": ["a.png", ...] (one RGB8 PNG per camera in policy.json's
order, relative to REQ.json; pixels reach the model as value / 255, as the server scales them),
"seed": u64, "steps": K (optional, default policy.json)}, ...]}``.
The output is ``{"results": [{"seed", "steps", "control_points": [[...]] (N x D), "noise": [[...]]}]}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .noise import server_noise
from .package import PolicySpec


class RequestError(ValueError):
    """A request whose fields do not match the policy's observation schema."""


def _observation(spec: PolicySpec, request: dict, index: int) -> list[np.ndarray]:
    """Encoder inputs [1, ...] (float32) of one request, in encoder-input order."""
    state = np.asarray(request.get("state"), dtype=np.float64)
    if state.shape != (spec.state_history, spec.state_dim):
        raise RequestError(
            f"requests[{index}].state: expected [{spec.state_history}, {spec.state_dim}], got {list(state.shape)}"
        )
    inputs = [spec.normalize_state(state)[None].astype(np.float32)]
    if spec.cameras:
        cam = spec.cameras[0]
        images = np.asarray(request.get("images"), dtype=np.float32)
        want = (len(spec.cameras), 3, cam["height"], cam["width"])
        if images.shape != want:
            raise RequestError(f"requests[{index}].images: expected {list(want)}, got {list(images.shape)}")
        inputs.append(images[None])
    extras = request.get("extras", {})
    for extra in spec.extras:
        value = np.asarray(extras.get(extra["name"]), dtype=np.float32)
        if value.shape != tuple(extra["shape"]):
            raise RequestError(
                f"requests[{index}].extras.{extra['name']}: expected {extra['shape']}, got {list(value.shape)}"
            )
        inputs.append(value[None])
    return inputs


def load_requests(path: Path) -> list[dict]:
    """The requests of REQ.json, with every ``image_files`` list read into ``images`` ([cams, 3, H, W])."""
    from PIL import Image

    requests = json.loads(Path(path).read_text())["requests"]
    for i, req in enumerate(requests):
        files = req.get("image_files")
        if files is None:
            continue
        frames = []
        for name in files:
            try:
                with Image.open(Path(path).parent / name) as img:
                    if img.mode != "RGB":
                        raise RequestError(f"requests[{i}].image_files: {name} is {img.mode}, expected RGB8")
                    frames.append(np.asarray(img, dtype=np.uint8).transpose(2, 0, 1))
            except OSError as err:
                raise RequestError(f"requests[{i}].image_files: {name}: {err}") from err
        req["images"] = (np.stack(frames).astype(np.float32) / np.float32(255.0)).tolist()
    return requests


def _seed_and_steps(spec: PolicySpec, request: dict, index: int) -> tuple[int, int]:
    if "seed" not in request:
        raise RequestError(f"requests[{index}].seed: required (parity needs the server's noise for a known seed)")
    steps = int(request.get("steps") or spec.sampler_steps)
    if steps < 1:
        raise RequestError(f"requests[{index}].steps: must be >= 1, got {steps}")
    return int(request["seed"]), steps


def reference_with_package(package_dir: Path, requests: list[dict]) -> list[dict]:
    """Control points from the package's ONNX graphs (ONNX Runtime, CPU)."""
    from .export import load_sessions, onnx_sample

    spec = PolicySpec.read(package_dir)
    enc, vel = load_sessions(package_dir)
    results = []
    for i, req in enumerate(requests):
        seed, steps = _seed_and_steps(spec, req, i)
        z = server_noise(seed, spec.num_control_points, spec.action_dim)
        points = onnx_sample(enc, vel, spec, _observation(spec, req, i), z[None], steps)[0]
        results.append({"seed": seed, "steps": steps, "control_points": points.tolist(), "noise": z.tolist()})
    return results


def reference_with_checkpoint(checkpoint: Path, requests: list[dict]) -> list[dict]:
    """Control points from the PyTorch model of a training checkpoint."""
    import torch

    from .export import EncoderGraph
    from .flow import sample_control_points
    from .model import Condition
    from .train import load_checkpoint

    model, spec, _ = load_checkpoint(checkpoint)
    results = []
    for i, req in enumerate(requests):
        seed, steps = _seed_and_steps(spec, req, i)
        z = server_noise(seed, spec.num_control_points, spec.action_dim)
        inputs = [torch.from_numpy(x) for x in _observation(spec, req, i)]
        with torch.no_grad():
            condition = Condition.from_flat(list(EncoderGraph(model)(*inputs)))
            points = sample_control_points(model, condition, torch.from_numpy(z)[None], steps)
        denorm = spec.denormalize_action(points.numpy().astype(np.float64))[0]
        results.append({"seed": seed, "steps": steps, "control_points": denorm.tolist(), "noise": z.tolist()})
    return results


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    parser = argparse.ArgumentParser(prog="python -m abp_train.sample", description=__doc__.split("\n\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path, help="training checkpoint (PyTorch sampler)")
    source.add_argument("--package", type=Path, help="model package directory (ONNX Runtime sampler)")
    parser.add_argument("--requests", type=Path, required=True, help="JSON file with the requests")
    parser.add_argument("--out", type=Path, help="write the results here instead of stdout")
    args = parser.parse_args(argv)
    try:
        requests = load_requests(args.requests)
    except RequestError as err:
        print(f"error: {args.requests}: {err}", file=sys.stderr)
        return 2
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as err:
        print(f"error: {args.requests}: cannot read a {{\"requests\": [...]}} file: {err}", file=sys.stderr)
        return 2
    try:
        if args.checkpoint:
            results = reference_with_checkpoint(args.checkpoint, requests)
        else:
            results = reference_with_package(args.package, requests)
    except RequestError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    text = json.dumps({"results": results}) + "\n"
    if args.out:
        args.out.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
