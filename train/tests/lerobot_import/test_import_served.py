"""LeRobot ACT and Diffusion Policy imported and served by the real abp-server, against LeRobot itself.

For each policy (checkpoints.py: LeRobot's config classes, seeded random weights, LeRobot's
``save_pretrained``), ``python -m abp_train.import_lerobot`` writes a raw-chunk package, and:

(a) the package's chunk graph, fed exactly what abp-server feeds it (the state normalized over
    policy.json's range in float32, the RGB bytes / 255, the request's seeded noise), returns LeRobot's
    own chunk to 1e-4 in action units: LeRobot's pre-processor, ``predict_action_chunk`` and
    post-processor, on the policy loaded back with LeRobot's ``from_pretrained``;
(b) abp-server, streaming the same observations, answers the control points of scipy's least-squares
    fit (``make_lsq_spline`` on the package's knots) of LeRobot's chunk.

The Diffusion Policy's initial noise: abp-server draws it from the request's seed with its documented
generator; LeRobot is given ``abp_train.noise.server_noise(seed, horizon, D)``, the independent Python
copy of that generator (pinned bit for bit against the Rust crates by tests/test_noise.py). Its DDIM
scheduler (eta 0) draws nothing else, so LeRobot's chunk for that noise is the one the server computes.
A DDPM checkpoint (LeRobot's default) imported with ``--scheduler ddim`` is compared with LeRobot's own
DDIM sampling of it (the same two config fields set before LeRobot builds the policy).
LeRobot's observation queue holds ``n_obs_steps`` states (oldest first, as abp's state history) and the
current camera frame in every slot (abp's observation carries one frame per camera).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from scipy.interpolate import make_lsq_spline

import checkpoints as ck
from abp_train.noise import server_noise
from abp_train.package import PolicySpec
from abpolicy import Basis, SplineError, ccr_refit
from abpolicy.client import PolicyClient
from conftest import run_import

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.utils import populate_queues

#: The issue's bound on |abp chunk - LeRobot chunk|, action units. Measured here: ACT 1.6e-6,
#: Diffusion Policy 1.5e-5 (actions of a few units; float32 on both sides, ten DDIM steps).
CHUNK_TOLERANCE = 1e-4
#: |served control points - scipy's fit of LeRobot's chunk|, action units. The server fits the chunk
#: its float32 graph returned; the fit maps a chunk difference e to at most ||B^+||_inf e, and the
#: measured worst case is 2.0e-6 (ACT) and 2.8e-5 (Diffusion Policy). The bound leaves a factor 3.5.
POINTS_TOLERANCE = 1e-4
#: Observations per policy and their seeds.
CASES = 3
CALL_TIMEOUT_S = 60.0


def _knots(spec: PolicySpec) -> np.ndarray:
    end = float(spec.history_steps + spec.horizon_steps - 1)
    inner = np.linspace(0.0, end, spec.num_control_points - spec.degree + 1)
    return np.concatenate([[0.0] * spec.degree, inner, [end] * spec.degree])


def scipy_points(spec: PolicySpec, chunk: np.ndarray) -> np.ndarray:
    """scipy's least-squares cubic B-spline of a chunk at the package's positions: N x D."""
    u = spec.raw_chunk.positions(spec.history_steps)
    return make_lsq_spline(u, chunk, _knots(spec), k=spec.degree).c


def observations(spec: PolicySpec, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A state history [history, state_dim] inside the statistics' range and one RGB frame [H, W, 3]."""
    rng = np.random.default_rng(seed)
    lo, hi = spec.state_min, spec.state_max
    state = lo + (hi - lo) * rng.uniform(0.1, 0.9, (spec.state_history, spec.state_dim))
    cam = spec.cameras[0]
    image = rng.integers(0, 256, (cam["height"], cam["width"], 3), dtype=np.uint8)
    return state.astype(np.float32), image


def lerobot_batch(pre, state_row: np.ndarray, image: np.ndarray) -> dict:
    """LeRobot's pre-processor on one observation: state [1, dim] and the frame as [1, 3, H, W] in [0, 1]."""
    frame = torch.from_numpy(image).permute(2, 0, 1).float().div(255.0)[None]
    return pre({"observation.state": torch.from_numpy(state_row)[None], ck.IMAGE_KEY: frame})


def lerobot_chunk(
    ckpt_dir: Path, state: np.ndarray, image: np.ndarray, noise: np.ndarray | None, overrides: dict | None = None
) -> np.ndarray:
    """LeRobot's own chunk in action units: from_pretrained, pre-processor, predict_action_chunk, post-processor.

    ``overrides`` are set on LeRobot's config before the policy is built (as a LeRobot user changes the
    sampler of a checkpoint)."""
    config_type = json.loads((ckpt_dir / "config.json").read_text())["type"]
    policy_class = ACTPolicy if config_type == "act" else DiffusionPolicy
    config = PreTrainedConfig.from_pretrained(ckpt_dir)
    for key, value in (overrides or {}).items():
        setattr(config, key, value)
    policy = policy_class.from_pretrained(ckpt_dir, config=config, strict=True).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt_dir))
    with torch.no_grad():
        if config_type == "act":
            chunk = policy.predict_action_chunk(lerobot_batch(pre, state[-1], image))
        else:
            policy.reset()
            for row in state:  # oldest first: the queue ends with the current observation
                batch = lerobot_batch(pre, row, image)
                batch.pop("action", None)  # as select_action does before it fills the queues
                batch["observation.images"] = torch.stack([batch[k] for k in policy.config.image_features], dim=-4)
                populate_queues(policy._queues, batch)
            chunk = policy.predict_action_chunk(batch, noise=torch.from_numpy(noise)[None])
        chunk = post(chunk)
    return chunk[0].double().numpy()


def package_chunk(package: Path, spec: PolicySpec, state: np.ndarray, image: np.ndarray, noise) -> np.ndarray:
    """The package's chunk.onnx on abp-server's inputs, denormalized to action units."""
    lo, hi = spec.state_min.astype(np.float32), spec.state_max.astype(np.float32)
    feeds = {
        "state": (np.float32(2.0) * (state - lo) / (hi - lo) - np.float32(1.0))[None].astype(np.float32),
        "images": (image.astype(np.float32) / np.float32(255.0)).transpose(2, 0, 1)[None, None],
    }
    if noise is not None:
        feeds["noise"] = noise[None]
    sess = ort.InferenceSession(str(package / "chunk.onnx"), providers=["CPUExecutionProvider"])
    return spec.denormalize_action(sess.run(["actions"], feeds)[0][0].astype(np.float64))


@dataclass
class Imported:
    """A LeRobot checkpoint, its imported package, and the config overrides LeRobot needs to match it."""

    ckpt: Path
    package: Path
    overrides: dict = field(default_factory=dict)


#: Loose fit bounds: random weights make chunks no spline is meant to carry; the fit is checked exactly below.
LOOSE_FIT = ("--fit-max-rms", "10", "--fit-max-abs", "10")


def imported(tmp_path_factory, name: str, write, *flags: str, overrides: dict | None = None) -> Imported:
    """A freshly written LeRobot checkpoint, imported by the CLI."""
    root = tmp_path_factory.mktemp(name)
    ckpt = write(root / "pretrained_model")
    package = root / f"{name}-imported"
    result = run_import("--checkpoint", ckpt, "--out", package, *flags)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "imported LeRobot" in result.stdout
    return Imported(ckpt, package, overrides or {})


@pytest.fixture(scope="module")
def act(tmp_path_factory) -> Imported:
    """ACT (chunk 16) imported with N = 8 control points."""
    return imported(tmp_path_factory, "act", ck.write_act, "--control-points", "8", *LOOSE_FIT)


@pytest.fixture(scope="module")
def act_raw(tmp_path_factory) -> Imported:
    """The same ACT imported as its raw chunk: degree 1, N = the chunk's 16 steps (a control point a step)."""
    return imported(
        tmp_path_factory, "act-raw", ck.write_act, "--degree", "1", "--control-points", str(ck.ACT_CHUNK), *LOOSE_FIT
    )


@pytest.fixture(scope="module")
def diffusion(tmp_path_factory) -> Imported:
    """Diffusion Policy (horizon 16, n_obs_steps 2, n_action_steps 8, DDIM 10 steps) with N = 6."""
    return imported(tmp_path_factory, "diffusion", ck.write_diffusion, "--control-points", "6", *LOOSE_FIT)


@pytest.fixture(scope="module")
def diffusion_ddpm(tmp_path_factory) -> Imported:
    """A DDPM Diffusion Policy (LeRobot's default scheduler) imported with ``--scheduler ddim
    --inference-steps 4``: LeRobot's reference is the same checkpoint with those two config fields set."""
    return imported(
        tmp_path_factory,
        "diffusion-ddpm",
        lambda d: ck.write_diffusion(d, seed=2, scheduler="DDPM"),
        "--scheduler", "ddim", "--inference-steps", "4", *LOOSE_FIT,
        overrides={"noise_scheduler_type": "DDIM", "num_inference_steps": 4},
    )


def test_the_act_package_declares_lerobots_chunk(act) -> None:
    spec = PolicySpec.read(act.package)
    assert spec.raw_chunk.chunk_steps == ck.ACT_CHUNK and spec.raw_chunk.start_steps == 0
    assert spec.raw_chunk.noise is None
    assert (spec.history_steps, spec.horizon_steps, spec.num_control_points) == (0, ck.ACT_CHUNK, 8)
    assert spec.state_history == 1 and spec.cameras == [{"name": ck.CAMERA, "width": ck.IMAGE_HW, "height": ck.IMAGE_HW}]


def test_one_executed_action_refits_an_imported_chunk(act) -> None:
    """P = 0: at the shortest round trip the executed window holds one action, at u = 0. The package's
    n_free must be solvable from it (the client runs an unsolvable chunk as predicted)."""
    spec = PolicySpec.read(act.package)
    assert (spec.ccr_n_free, spec.ccr_last_point_weight) == (2, 0.05)
    basis = Basis.for_chunk(spec.degree, spec.num_control_points, spec.horizon_steps)
    rng = np.random.default_rng(0)
    predicted = rng.uniform(-1.0, 1.0, (spec.num_control_points, ck.ACTION_DIM))
    executed = predicted[:1] + 0.1  # the first control point is the chunk's value at u = 0 (clamped)
    refit = ccr_refit(basis, predicted, [0.0], executed, n_free=spec.ccr_n_free,
                      last_point_weight=spec.ccr_last_point_weight)
    # Continuity: the refitted chunk starts at the executed action (the one sample, fitted exactly).
    np.testing.assert_allclose(np.asarray(refit.control_points)[0], executed[0], atol=1e-9)
    with pytest.raises(SplineError):
        ccr_refit(basis, predicted, [0.0], executed, n_free=4, last_point_weight=spec.ccr_last_point_weight)


def test_the_raw_act_package_is_a_polyline_through_every_action(act_raw) -> None:
    spec = PolicySpec.read(act_raw.package)
    assert (spec.degree, spec.num_control_points, spec.horizon_steps) == (1, ck.ACT_CHUNK, ck.ACT_CHUNK)
    assert spec.raw_chunk.chunk_steps == ck.ACT_CHUNK and spec.raw_chunk.start_steps == 0


def test_a_degree_without_enough_control_points_is_refused(tmp_path) -> None:
    """Degree 3 needs at least 4 control points: one line, exit 1, no package."""
    ckpt = ck.write_act(tmp_path / "pretrained_model")
    out = tmp_path / "pkg"
    result = run_import("--checkpoint", ckpt, "--out", out, "--degree", "3", "--control-points", "3")
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1].endswith("--control-points 3 must be in 4..=16 (the chunk's length)")
    assert not out.exists()


def test_the_diffusion_package_declares_lerobots_slice_and_noise(diffusion) -> None:
    spec = PolicySpec.read(diffusion.package)
    assert spec.raw_chunk.chunk_steps == ck.DP_ACTION_STEPS and spec.raw_chunk.start_steps == 0
    assert spec.raw_chunk.noise == (ck.DP_HORIZON, ck.ACTION_DIM)
    assert spec.state_history == ck.DP_OBS_STEPS


@pytest.mark.parametrize("kind", ["act", "act_raw", "diffusion", "diffusion_ddpm"])
def test_served_chunks_equal_lerobots_predict_action_chunk(kind, request, abp_server) -> None:
    policy: Imported = request.getfixturevalue(kind)
    package = policy.package
    spec = PolicySpec.read(package)
    server = abp_server(package)
    worst_chunk = worst_points = 0.0
    with PolicyClient(server.url, timeout=CALL_TIMEOUT_S) as client, client.stream() as stream:
        for case in range(CASES):
            state, image = observations(spec, 100 + case)
            seed = 7 + case
            noise = server_noise(seed, *spec.raw_chunk.noise) if spec.raw_chunk.noise else None
            reference = lerobot_chunk(policy.ckpt, state, image, noise, policy.overrides)
            assert reference.shape == (spec.raw_chunk.chunk_steps, spec.action_dim)
            ours = package_chunk(package, spec, state, image, noise)
            worst_chunk = max(worst_chunk, float(np.max(np.abs(ours - reference))))
            served = stream.predict(state, images={ck.CAMERA: image}, seed=seed)
            expected = scipy_points(spec, reference)
            if spec.degree == 1:
                # A polyline with a knot on every step: its control points are the chunk itself.
                assert expected.shape == reference.shape
                np.testing.assert_allclose(expected, reference, rtol=0, atol=1e-12)
            worst_points = max(worst_points, float(np.max(np.abs(served.control_points - expected))))
            # The chunk varies with the observation: the comparison is not of constants.
            assert np.ptp(reference, axis=0).max() > 1e-2
    print(f"{kind}: |chunk - LeRobot| {worst_chunk:.2e}, |served points - scipy fit of LeRobot| {worst_points:.2e}")
    assert worst_chunk <= CHUNK_TOLERANCE
    assert worst_points <= POINTS_TOLERANCE


def test_the_diffusion_chunk_follows_the_noise(diffusion) -> None:
    """Two seeds, two chunks: the noise input reaches the loop (and LeRobot agrees for both)."""
    spec = PolicySpec.read(diffusion.package)
    state, image = observations(spec, 5)
    chunks = [package_chunk(diffusion.package, spec, state, image, server_noise(s, *spec.raw_chunk.noise)) for s in (1, 2)]
    assert np.max(np.abs(chunks[0] - chunks[1])) > 1e-3
    for s, chunk in zip((1, 2), chunks):
        reference = lerobot_chunk(diffusion.ckpt, state, image, server_noise(s, *spec.raw_chunk.noise))
        assert np.max(np.abs(chunk - reference)) <= CHUNK_TOLERANCE
