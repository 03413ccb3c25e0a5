"""The model package contract (DESIGN.md "Model package"): ``policy.json`` and the ONNX input/output names.

Kept free of PyTorch so that readers of a package (tests, tools) need only numpy.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: File names inside a package directory.
POLICY_JSON = "policy.json"
ENCODER_ONNX = "encoder.onnx"
VELOCITY_ONNX = "velocity.onnx"
#: Graphs of the optional layouts (``policy.json`` ``layouts``; :mod:`abp_train.layout`).
SCHEDULE_ONNX = "schedule.onnx"
STEP_ONNX = "step.onnx"
SAMPLE_ONNX = "sample.onnx"
#: Encoder input names fixed by the contract (extras are named after themselves).
STATE_INPUT = "state"
IMAGES_INPUT = "images"
#: Velocity input and output names fixed by the contract.
X_INPUT = "x"
T_INPUT = "t"
V_OUTPUT = "v"
#: Input (the noise) and output (the normalized sample) of ``sample.onnx``.
Z_INPUT = "z"
SAMPLE_OUTPUT = "sample"
#: Version of the ``layouts`` object this code writes; a server refuses a newer one by name.
LAYOUTS_VERSION = 2
#: CCR defaults of DESIGN.md ("Timing and CCR").
DEFAULT_CCR_N_FREE = 4
DEFAULT_CCR_LAST_POINT_WEIGHT = 0.05
#: Default control rate of the client, Hz.
DEFAULT_CONTROL_RATE_HZ = 30.0
#: ``policy.json`` ``kind`` of a raw-chunk package (docs/model-package.md, "Raw-chunk packages"); absent
#: or ``flow`` is the encoder + velocity package.
KIND_FLOW = "flow"
KIND_RAW_CHUNK = "raw_chunk"
#: The one graph of a raw-chunk package, its noise input and its output.
CHUNK_ONNX = "chunk.onnx"
NOISE_INPUT = "noise"
ACTIONS_OUTPUT = "actions"


@dataclass
class RawChunk:
    """``policy.json`` ``raw_chunk``: the raw action chunk ``chunk.onnx`` returns, which abp-server fits.

    Action j of the chunk is for ``t_obs + (start_steps + j) / rate_hz``, spline position
    ``u = history_steps + start_steps + j``; ``rate_hz`` equals the package's control rate. ``noise``
    ``(rows, cols)``: the graph takes ``noise`` [B, rows, cols] (standard normal, seeded per request).
    ``max_rms`` / ``max_abs``: the server's load-time bounds on the fit residual of its probe chunk, in
    action units.
    """

    chunk_steps: int
    rate_hz: float
    start_steps: int = 0
    noise: tuple[int, int] | None = None
    max_rms: float = 1e-3
    max_abs: float = 1e-2

    def to_json(self) -> dict:
        """The ``raw_chunk`` object."""
        out: dict = {"chunk_steps": self.chunk_steps, "rate_hz": self.rate_hz, "start_steps": self.start_steps}
        if self.noise is not None:
            out["noise"] = [int(self.noise[0]), int(self.noise[1])]
        out["fit"] = {"max_rms": self.max_rms, "max_abs": self.max_abs}
        return out

    @staticmethod
    def from_json(d: dict) -> "RawChunk":
        """Parse a ``raw_chunk`` object (KeyError names a missing key)."""
        noise = d.get("noise")
        return RawChunk(
            chunk_steps=d["chunk_steps"],
            rate_hz=d["rate_hz"],
            start_steps=d["start_steps"],
            noise=None if noise is None else (int(noise[0]), int(noise[1])),
            max_rms=d["fit"]["max_rms"],
            max_abs=d["fit"]["max_abs"],
        )

    def positions(self, history_steps: int) -> np.ndarray:
        """Spline positions u of the chunk's actions, the x of scipy's ``make_lsq_spline`` fit."""
        return history_steps + self.start_steps + np.arange(self.chunk_steps, dtype=np.float64)


@dataclass
class Layouts:
    """``policy.json`` ``layouts``: the graphs a package holds beyond encoder.onnx + velocity.onnx.

    Absent, a package is the per-step layout (version 1). ``hoisted``: ``schedule.onnx`` + ``step.onnx``;
    ``unrolled_steps``: ``sample.onnx`` runs that many Euler steps in one graph; ``precision``: what every
    graph of the package computes in (``fp32``, ``int8`` weights, or ``fp16``).
    """

    hoisted: bool = True
    unrolled_steps: int | None = None
    precision: str = "fp32"
    version: int = LAYOUTS_VERSION

    def to_json(self) -> dict:
        """The ``layouts`` object."""
        out = {"version": self.version, "hoisted": self.hoisted, "precision": self.precision}
        if self.unrolled_steps is not None:
            out["unrolled_steps"] = self.unrolled_steps
        return out

    @staticmethod
    def from_json(d: dict) -> "Layouts":
        """Parse a ``layouts`` object (ValueError for a version this code does not know)."""
        if d.get("version") != LAYOUTS_VERSION:
            raise ValueError(f"layouts version {d.get('version')!r} is not {LAYOUTS_VERSION}")
        return Layouts(
            hoisted=bool(d.get("hoisted", False)),
            unrolled_steps=d.get("unrolled_steps"),
            precision=d.get("precision", "fp32"),
        )


@dataclass
class PolicySpec:
    """Everything ``policy.json`` holds, with the normalization stats as arrays."""

    name: str
    version: str
    action_names: list[str]
    degree: int
    num_control_points: int
    history_steps: int
    horizon_steps: int
    control_rate_hz: float
    state_dim: int
    state_history: int
    action_min: np.ndarray
    action_max: np.ndarray
    state_min: np.ndarray
    state_max: np.ndarray
    cameras: list[dict] = field(default_factory=list)  # [{"name", "width", "height"}]
    extras: list[dict] = field(default_factory=list)  # [{"name", "shape"[, "min", "max"]}]
    sampler_steps: int = 10
    refit_dims: list[int] = field(default_factory=list)
    ccr_n_free: int = DEFAULT_CCR_N_FREE
    ccr_last_point_weight: float = DEFAULT_CCR_LAST_POINT_WEIGHT
    layouts: Layouts | None = None
    #: Set for a raw-chunk package (``kind`` ``raw_chunk``, one ``chunk.onnx``); None for a flow package.
    raw_chunk: RawChunk | None = None

    @property
    def action_dim(self) -> int:
        """D, the number of action dimensions."""
        return len(self.action_names)

    def encoder_input_names(self) -> list[str]:
        """``state``, then ``images`` if there are cameras, then each extra's name, in policy.json order."""
        names = [STATE_INPUT]
        if self.cameras:
            names.append(IMAGES_INPUT)
        return names + [e["name"] for e in self.extras]

    def to_json(self) -> dict:
        """The ``policy.json`` object."""
        return {
            "name": self.name,
            "version": self.version,
            **({"kind": KIND_RAW_CHUNK} if self.raw_chunk is not None else {}),
            "action_dim": self.action_dim,
            "action_names": list(self.action_names),
            "spline": {
                "degree": self.degree,
                "num_control_points": self.num_control_points,
                "history_steps": self.history_steps,
                "horizon_steps": self.horizon_steps,
            },
            "control_rate_hz": self.control_rate_hz,
            **({"raw_chunk": self.raw_chunk.to_json()} if self.raw_chunk is not None else {}),
            "observation": {
                "state_dim": self.state_dim,
                "state_history": self.state_history,
                "cameras": [dict(c) for c in self.cameras],
                "extras": [_extra_json(e) for e in self.extras],
            },
            "normalization": {
                "type": "minmax",
                "action_min": _floats(self.action_min),
                "action_max": _floats(self.action_max),
                "state_min": _floats(self.state_min),
                "state_max": _floats(self.state_max),
            },
            "sampler": {"steps": self.sampler_steps},
            "refit_dims": list(self.refit_dims),
            "ccr": {"n_free": self.ccr_n_free, "last_point_weight": self.ccr_last_point_weight},
            **({"layouts": self.layouts.to_json()} if self.layouts is not None else {}),
        }

    @staticmethod
    def from_json(d: dict) -> "PolicySpec":
        """Parse a ``policy.json`` object (KeyError names a missing key)."""
        sp, ob, no = d["spline"], d["observation"], d["normalization"]
        if no["type"] != "minmax":
            raise ValueError(f"normalization type {no['type']!r} is not supported (only minmax)")
        kind = d.get("kind", KIND_FLOW)
        if kind not in (KIND_FLOW, KIND_RAW_CHUNK):
            raise ValueError(f"package kind {kind!r} is not {KIND_FLOW!r} or {KIND_RAW_CHUNK!r}")
        if (kind == KIND_RAW_CHUNK) != ("raw_chunk" in d):
            raise ValueError(f"kind {kind!r} and the presence of raw_chunk disagree")
        return PolicySpec(
            name=d["name"],
            version=d["version"],
            action_names=list(d["action_names"]),
            degree=sp["degree"],
            num_control_points=sp["num_control_points"],
            history_steps=sp["history_steps"],
            horizon_steps=sp["horizon_steps"],
            control_rate_hz=d["control_rate_hz"],
            state_dim=ob["state_dim"],
            state_history=ob["state_history"],
            cameras=list(ob.get("cameras", [])),
            extras=list(ob.get("extras", [])),
            action_min=np.asarray(no["action_min"], dtype=np.float64),
            action_max=np.asarray(no["action_max"], dtype=np.float64),
            state_min=np.asarray(no["state_min"], dtype=np.float64),
            state_max=np.asarray(no["state_max"], dtype=np.float64),
            sampler_steps=d["sampler"]["steps"],
            refit_dims=list(d["refit_dims"]),
            ccr_n_free=d["ccr"]["n_free"],
            ccr_last_point_weight=d["ccr"]["last_point_weight"],
            layouts=Layouts.from_json(d["layouts"]) if "layouts" in d else None,
            raw_chunk=RawChunk.from_json(d["raw_chunk"]) if "raw_chunk" in d else None,
        )

    def write(self, directory: Path) -> Path:
        """Write ``policy.json`` into a package directory; returns its path."""
        path = Path(directory) / POLICY_JSON
        path.write_text(json.dumps(self.to_json(), indent=2) + "\n")
        return path

    @staticmethod
    def read(directory: Path) -> "PolicySpec":
        """Read ``policy.json`` from a package directory."""
        return PolicySpec.from_json(json.loads((Path(directory) / POLICY_JSON).read_text()))

    def normalize_state(self, state: np.ndarray) -> np.ndarray:
        """Raw state -> [-1, 1] (what the server does before the encoder)."""
        return 2.0 * (state - self.state_min) / (self.state_max - self.state_min) - 1.0

    def denormalize_action(self, points: np.ndarray) -> np.ndarray:
        """Normalized control points -> action units (what the server does after sampling)."""
        return (points + 1.0) * 0.5 * (self.action_max - self.action_min) + self.action_min


def _floats(a: np.ndarray) -> list[float]:
    """A 1-D array as a list of Python floats, rounded to float32 so that server and Python agree."""
    return [float(x) for x in np.asarray(a, dtype=np.float32)]


def _extra_json(extra: dict) -> dict:
    """One ``observation.extras[]`` entry: name and shape, and the training range when recorded.

    The server refuses extra values far outside ``[min, max]`` (``abp-server --range-margin``); the
    encoder normalizes the extra with the same statistics inside the graph.
    """
    out = {"name": extra["name"], "shape": list(extra["shape"])}
    if "min" in extra or "max" in extra:
        out["min"] = _floats(extra["min"])
        out["max"] = _floats(extra["max"])
    return out
