"""`abpolicy.client` against the real `abp-server` with the oracle model (DESIGN.md, "oracle").

The oracle's served control points have a closed form, c_i = s + (g - s) * i / (N - 1) with s the
newest state row and g the `goal` extra, whatever the noise and the step count: every answer is
checked against it, computed here independently in float64 from the float32 values sent.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import socket
import subprocess
import time
from pathlib import Path
from typing import TYPE_CHECKING

import grpc
import numpy as np
import numpy.typing as npt
import pytest

from abpolicy.client import (
    CameraSpec,
    CcrDefaults,
    ExtraSpec,
    ObservationSpec,
    PolicyClient,
    PolicyError,
    PolicySpec,
    Prediction,
    SplineSpec,
    TlsConfig,
    build_request,
)
from abpolicy.v1 import policy_pb2

if TYPE_CHECKING:  # fixtures come from conftest.py; importing it at run time ties the import mode
    from conftest import AbpServer, ServerFactory

#: The oracle model package (the same as conftest's `oracle_server` serves).
ORACLE_MODEL_DIR = Path(__file__).resolve().parents[2] / "models" / "oracle"

#: The oracle package's policy.json: what the spec must say.
POLICY = json.loads((ORACLE_MODEL_DIR / "policy.json").read_text())
#: Oracle shapes (policy.json).
HISTORY = POLICY["observation"]["state_history"]
STATE_DIM = POLICY["observation"]["state_dim"]
N_POINTS = POLICY["spline"]["num_control_points"]
ACTION_DIM = POLICY["action_dim"]
#: Tolerance on served control points. The server works in float32 (normalize, K Euler steps,
#: denormalize) on values of magnitude <= 2, where one float32 ulp is 2.4e-7; observed worst case
#: over a few hundred random requests and K in 1..200 is 5 eps32 = 6e-7. Allow 16 eps32 = 1.9e-6.
TOLERANCE = 16 * float(np.finfo(np.float32).eps)
#: Deadline of the calls in these tests, in seconds.
CALL_TIMEOUT_S = 10.0
#: Deadline given to a client of a port where nothing listens; it must fail well before it.
DEAD_PORT_TIMEOUT_S = 3.0


def oracle_expected(state: npt.ArrayLike, goal: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The oracle's closed form, N x D, from the float32 values actually sent."""
    s = np.asarray(state, dtype=np.float32)[-1].astype(np.float64)
    g = np.asarray(goal, dtype=np.float32).astype(np.float64)
    frac = np.arange(N_POINTS, dtype=np.float64)[:, None] / (N_POINTS - 1)
    return s + (g - s) * frac


def random_observation(rng: np.random.Generator) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """A state history and goal uniform in the oracle's normalization range [-2, 2]."""
    return rng.uniform(-2.0, 2.0, (HISTORY, STATE_DIM)), rng.uniform(-2.0, 2.0, STATE_DIM)


def assert_oracle(pred: Prediction, state: npt.ArrayLike, goal: npt.ArrayLike) -> None:
    """`pred` carries the oracle's closed-form control points, as a float64 N x D array."""
    assert pred.control_points.shape == (N_POINTS, ACTION_DIM)
    assert pred.control_points.dtype == np.float64
    np.testing.assert_allclose(pred.control_points, oracle_expected(state, goal), rtol=0, atol=TOLERANCE)
    assert pred.model_version == POLICY["version"]


def expected_knots() -> npt.NDArray[np.float64]:
    """DESIGN.md: clamped uniform knots, breakpoints linspace(0, T-1, N-p+1), ends repeated p+1 times."""
    p = POLICY["spline"]["degree"]
    t = POLICY["spline"]["history_steps"] + POLICY["spline"]["horizon_steps"]
    inner = np.linspace(0.0, t - 1, N_POINTS - p + 1)
    return np.concatenate([np.zeros(p), inner, np.full(p, t - 1.0)])


def free_port() -> int:
    """A loopback port nothing listens on (bound and released; nothing else here takes it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def client(oracle_url: str) -> PolicyClient:
    """One client of the module's oracle server."""
    with PolicyClient(oracle_url, timeout=CALL_TIMEOUT_S) as c:
        yield c


# --- spec ---------------------------------------------------------------------------------------


def test_spec_is_what_the_oracle_package_says(client: PolicyClient) -> None:
    spec = client.spec()
    obs = POLICY["observation"]
    assert spec == PolicySpec(
        model_name=POLICY["name"],
        model_version=POLICY["version"],
        action_dim=POLICY["action_dim"],
        action_names=tuple(POLICY["action_names"]),
        spline=SplineSpec(
            degree=POLICY["spline"]["degree"],
            num_control_points=POLICY["spline"]["num_control_points"],
            history_steps=POLICY["spline"]["history_steps"],
            horizon_steps=POLICY["spline"]["horizon_steps"],
            knots=expected_knots(),
        ),
        control_rate_hz=POLICY["control_rate_hz"],
        observation=ObservationSpec(
            state_dim=obs["state_dim"],
            state_history=obs["state_history"],
            cameras=tuple(CameraSpec(c["name"], c["width"], c["height"]) for c in obs["cameras"]),
            extras=tuple(ExtraSpec(e["name"], tuple(e["shape"])) for e in obs["extras"]),
        ),
        refit_dims=tuple(POLICY["refit_dims"]),
        default_steps=POLICY["sampler"]["steps"],
        ccr=CcrDefaults(POLICY["ccr"]["n_free"], POLICY["ccr"]["last_point_weight"]),
        action_min=np.array(POLICY["normalization"]["action_min"]),
        action_max=np.array(POLICY["normalization"]["action_max"]),
        # Not in policy.json: the server's --max-message-bytes default (16 MiB).
        max_request_bytes=16 * 1024 * 1024,
    )
    # The knots as DESIGN.md spells them for the oracle: T = 40, breakpoints 0, 7.8, ..., 39.
    np.testing.assert_array_equal(spec.spline.knots, [0, 0, 0, 0, 7.8, 15.6, 23.4, 31.2, 39, 39, 39, 39])


def test_spec_is_frozen_and_its_arrays_read_only(client: PolicyClient) -> None:
    spec = client.spec()
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.action_dim = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        spec.spline.knots[0] = 1.0
    assert client.spec(refresh=True) == spec


# --- predict ------------------------------------------------------------------------------------


@pytest.mark.parametrize("steps", [None, 1, 3, 25])
def test_predict_returns_the_oracle_closed_form(client: PolicyClient, steps: int | None) -> None:
    rng = np.random.default_rng(100 + (steps or 0))
    for _ in range(5):
        state, goal = random_observation(rng)
        pred = client.predict(state, extras={"goal": goal}, seed=int(rng.integers(2**63)), steps=steps)
        assert_oracle(pred, state, goal)
        assert pred.timings.batch_size >= 1
        assert 0.0 <= pred.timings.queue_wait_ms <= pred.timings.total_ms
        assert pred.round_trip_ms > 0.0
        with pytest.raises(ValueError):
            pred.control_points[0, 0] = 0.0  # read-only


def test_predict_accepts_lists_and_float32(client: PolicyClient) -> None:
    rng = np.random.default_rng(7)
    state, goal = random_observation(rng)
    state32, goal32 = state.astype(np.float32), goal.astype(np.float32)
    a = client.predict(state32.tolist(), extras={"goal": list(goal32)}, seed=1)
    b = client.predict(state32, extras={"goal": goal32}, seed=1)
    assert_oracle(a, state, goal)
    # The same values and seed, however they were passed: the same answer bit for bit (without a
    # seed the noise differs and so may the last float32 bit).
    np.testing.assert_array_equal(a.control_points, b.control_points)


def test_the_seed_is_deterministic_and_the_oracle_ignores_the_noise(client: PolicyClient) -> None:
    rng = np.random.default_rng(3)
    state, goal = random_observation(rng)
    first = client.predict(state, extras={"goal": goal}, seed=42)
    again = client.predict(state, extras={"goal": goal}, seed=42)
    # Same seed and observation: the same answer, bit for bit.
    np.testing.assert_array_equal(first.control_points, again.control_points)
    # DESIGN.md: Euler on the uniform grid lands on the oracle's target whatever the noise, so other
    # seeds and no seed give the closed form too.
    for seed in (0, 1, 2**64 - 1, None):
        assert_oracle(client.predict(state, extras={"goal": goal}, seed=seed), state, goal)


# --- stream -------------------------------------------------------------------------------------


def test_stream_answers_each_request_in_order(client: PolicyClient) -> None:
    rng = np.random.default_rng(5)
    with client.stream() as session:
        ids = []
        for i in range(10):
            state, goal = random_observation(rng)
            pred = session.predict(state, extras={"goal": goal}, seed=i, steps=[None, 2, 10][i % 3])
            assert_oracle(pred, state, goal)  # each answer is its own request's
            ids.append(pred.request_id)
        assert ids == list(range(1, 11))
        assert session.stale_responses == 0
    with pytest.raises(PolicyError) as err:
        session.predict(state, extras={"goal": goal})
    assert err.value.code == grpc.StatusCode.CANCELLED
    session.close()  # idempotent


def test_a_late_answer_is_a_deadline_error_and_is_dropped_when_it_comes(client: PolicyClient) -> None:
    rng = np.random.default_rng(4)
    slow_state, slow_goal = random_observation(rng)
    state, goal = random_observation(rng)
    with client.stream() as session:
        # 1000 denoising steps take far longer than a millisecond: the answer cannot be in time.
        with pytest.raises(PolicyError) as err:
            session.predict(slow_state, extras={"goal": slow_goal}, steps=1000, timeout=0.001)
        assert err.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert err.value.request_id == 1
        # The next request gets its own answer; the late one for request 1 is dropped on the way.
        pred = session.predict(state, extras={"goal": goal})
        assert pred.request_id == 2
        assert_oracle(pred, state, goal)
        assert session.stale_responses == 1


def test_two_streams_on_one_client_are_independent(client: PolicyClient) -> None:
    rng = np.random.default_rng(6)
    with client.stream() as a, client.stream() as b:
        for _ in range(3):
            sa, ga = random_observation(rng)
            sb, gb = random_observation(rng)
            assert_oracle(a.predict(sa, extras={"goal": ga}), sa, ga)
            assert_oracle(b.predict(sb, extras={"goal": gb}), sb, gb)


# --- client-side validation ---------------------------------------------------------------------

#: (keyword arguments of predict on top of a good observation, text the ValueError must contain)
BAD_INPUTS = [
    ({"state": np.zeros((HISTORY, STATE_DIM + 1))}, "state: shape (8, 8), expected"),
    ({"state": np.zeros((STATE_DIM, HISTORY + 1))}, "state_history x state_dim = (8, 7)"),
    ({"state": np.zeros(HISTORY * STATE_DIM)}, "state: shape (56,)"),
    ({"state": np.zeros(STATE_DIM)}, "state: shape (7,)"),  # history is 8: one row is not enough
    ({"state": np.full((HISTORY, STATE_DIM), np.nan)}, "not finite"),
    ({"state": np.full((HISTORY, STATE_DIM), 1e39)}, "not finite in float32"),
    ({"state": np.full((HISTORY, STATE_DIM), "a")}, "expected real numbers"),
    ({"extras": {}}, "missing ['goal']"),
    ({"extras": {"goal": np.zeros(STATE_DIM), "speed": np.zeros(1)}}, "unknown ['speed']"),
    ({"extras": {"goal": np.zeros((1, STATE_DIM))}}, "extras['goal']: shape (1, 7), expected (7,)"),
    ({"images": {"wrist": np.zeros((4, 4, 3), np.uint8)}}, "images: unknown ['wrist']"),
    ({"seed": -1}, "seed"),
    ({"seed": 2**64}, "seed"),
    ({"steps": 0}, "steps"),
]


@pytest.mark.parametrize(("kwargs", "message"), BAD_INPUTS)
def test_bad_input_is_a_value_error_before_any_round_trip(
    client: PolicyClient, oracle_server: AbpServer, kwargs: dict, message: str
) -> None:
    client.spec()  # cached: the check below needs no call at all
    sent_before = oracle_server.metric_sum("abp_requests_total")
    args = {"state": np.zeros((HISTORY, STATE_DIM)), "extras": {"goal": np.zeros(STATE_DIM)}, **kwargs}
    with pytest.raises(ValueError) as err:
        client.predict(**args)
    assert message in str(err.value)
    with client.stream() as session, pytest.raises(ValueError):
        session.predict(**args)
    assert oracle_server.metric_sum("abp_requests_total") == sent_before


def test_a_stream_stays_usable_after_a_value_error(client: PolicyClient) -> None:
    state, goal = random_observation(np.random.default_rng(8))
    with client.stream() as session:
        with pytest.raises(ValueError):
            session.predict(state[:-1], extras={"goal": goal})
        pred = session.predict(state, extras={"goal": goal})
        assert_oracle(pred, state, goal)
        assert pred.request_id == 2  # ids are used up even by requests refused client-side


# --- server refusals ----------------------------------------------------------------------------

#: Requests only the server can refuse (the spec carries neither value ranges nor the step cap):
#: (state value at [2, 3], goal, steps, substrings of the server's message).
SERVER_REFUSALS = [
    (100.0, 0.0, None, ["state[17]", "outside the allowed range [-42, 42]"]),
    (0.0, -100.0, None, ["extras[goal].data[0]", "outside the allowed range"]),
    (0.0, 0.0, 1001, ["steps", "1..=1000"]),
]


@pytest.mark.parametrize(("state_value", "goal_value", "steps", "message"), SERVER_REFUSALS)
def test_a_refused_request_is_a_policy_error_with_the_servers_message(
    client: PolicyClient, state_value: float, goal_value: float, steps: int | None, message: list[str]
) -> None:
    state = np.zeros((HISTORY, STATE_DIM))
    state[2, 3] = state_value
    goal = np.full(STATE_DIM, goal_value)
    with pytest.raises(PolicyError) as err:
        client.predict(state, extras={"goal": goal}, steps=steps)
    assert isinstance(err.value, RuntimeError)
    assert err.value.code == grpc.StatusCode.INVALID_ARGUMENT
    for part in message:
        assert part in err.value.message
    assert str(err.value).startswith("INVALID_ARGUMENT: ")

    good_state, good_goal = random_observation(np.random.default_rng(9))
    with client.stream() as session:
        assert_oracle(session.predict(good_state, extras={"goal": good_goal}), good_state, good_goal)
        with pytest.raises(PolicyError) as err:
            session.predict(state, extras={"goal": goal}, steps=steps)
        assert err.value.code == grpc.StatusCode.INVALID_ARGUMENT
        assert err.value.request_id == 2
        for part in message:
            assert part in err.value.message
        # The stream goes on serving the next request.
        after = session.predict(good_state, extras={"goal": good_goal})
        assert_oracle(after, good_state, good_goal)
        assert after.request_id == 3


# --- transport failures -------------------------------------------------------------------------


def test_nothing_listening_is_unavailable_promptly() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    with PolicyClient(url, timeout=DEAD_PORT_TIMEOUT_S) as c:
        for call in (c.spec, c.stream):
            start = time.monotonic()
            with pytest.raises(PolicyError) as err:
                call()
            assert err.value.code == grpc.StatusCode.UNAVAILABLE, err.value
            assert time.monotonic() - start < DEAD_PORT_TIMEOUT_S
        with pytest.raises(PolicyError) as err:
            c.wait_ready(timeout=0.5)
        assert err.value.code == grpc.StatusCode.UNAVAILABLE


def test_a_stream_whose_server_dies_raises_unavailable_and_stays_failed(
    abp_server_factory: ServerFactory,
) -> None:
    server = abp_server_factory("--plaintext")
    state, goal = random_observation(np.random.default_rng(10))
    with PolicyClient(server.url, timeout=CALL_TIMEOUT_S) as c, c.stream() as session:
        assert_oracle(session.predict(state, extras={"goal": goal}), state, goal)
        server.stop()
        start = time.monotonic()
        with pytest.raises(PolicyError) as err:
            session.predict(state, extras={"goal": goal})
        assert err.value.code == grpc.StatusCode.UNAVAILABLE, err.value
        assert time.monotonic() - start < CALL_TIMEOUT_S
        with pytest.raises(PolicyError) as again:
            session.predict(state, extras={"goal": goal})
        assert again.value is err.value


def test_a_closed_client_refuses_calls(oracle_url: str) -> None:
    c = PolicyClient(oracle_url)
    session = c.stream()
    c.close()
    for call in (c.spec, lambda: session.predict(np.zeros((HISTORY, STATE_DIM)))):
        with pytest.raises(PolicyError) as err:
            call()
        assert err.value.code == grpc.StatusCode.CANCELLED
    c.close()  # idempotent


# --- bearer tokens ------------------------------------------------------------------------------

TOKEN = "robot-7-token-0123456789"


@pytest.fixture(scope="module")
def token_server(abp_server_factory: ServerFactory, tmp_path_factory: pytest.TempPathFactory) -> AbpServer:
    """An oracle server that accepts only `TOKEN` (named `robot-7`)."""
    tokens = tmp_path_factory.mktemp("auth") / "tokens.txt"
    tokens.write_text(f"# test tokens\nrobot-7:{TOKEN}\n")
    return abp_server_factory("--plaintext", "--auth-tokens", str(tokens))


def test_the_right_token_is_accepted(token_server: AbpServer) -> None:
    state, goal = random_observation(np.random.default_rng(11))
    with PolicyClient(token_server.url, token=TOKEN, timeout=CALL_TIMEOUT_S) as c:
        assert c.spec().model_name == POLICY["name"]
        assert_oracle(c.predict(state, extras={"goal": goal}), state, goal)
        with c.stream() as session:
            assert_oracle(session.predict(state, extras={"goal": goal}), state, goal)


@pytest.mark.parametrize("token", [None, "wrong-token", TOKEN + "x"])
def test_a_wrong_or_missing_token_is_unauthenticated(token_server: AbpServer, token: str | None) -> None:
    with PolicyClient(token_server.url, token=token, timeout=CALL_TIMEOUT_S) as c:
        with pytest.raises(PolicyError) as err:
            c.spec()
        assert err.value.code == grpc.StatusCode.UNAUTHENTICATED, err.value
        with pytest.raises(PolicyError) as err:
            c.stream()
        assert err.value.code == grpc.StatusCode.UNAUTHENTICATED


# --- TLS ----------------------------------------------------------------------------------------


def _openssl(*args: str | Path) -> None:
    subprocess.run(["openssl", *map(str, args)], check=True, capture_output=True)


def make_pki(root: Path) -> dict[str, Path]:
    """A CA, a server certificate for 127.0.0.1 / localhost, and a client certificate, via openssl."""
    p = {n: root / f"{n}.pem" for n in ("ca", "ca_key", "server", "server_key", "client", "client_key")}
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", p["ca_key"], "-out", p["ca"], "-days", "1", "-subj", "/CN=abp test CA",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign")
    for who, ext in (("server", "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth"),
                     ("client", "extendedKeyUsage=clientAuth")):
        csr, ext_file = root / f"{who}.csr", root / f"{who}.ext"
        ext_file.write_text(ext + "\n")
        _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                 "-keyout", p[f"{who}_key"], "-out", csr, "-subj", f"/CN=abp-{who}")
        _openssl("x509", "-req", "-in", csr, "-CA", p["ca"], "-CAkey", p["ca_key"], "-CAcreateserial",
                 "-out", p[who], "-days", "1", "-extfile", ext_file)
    return p


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Test certificates (openssl is part of the base system; without it this is the one skip)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not on PATH: cannot make test certificates")
    return make_pki(tmp_path_factory.mktemp("pki"))


def test_mutual_tls_with_a_client_certificate(
    abp_server_factory: ServerFactory, pki: dict[str, Path]
) -> None:
    mtls = TlsConfig(
        root_certificates=pki["ca"], client_certificate=pki["client"], client_key=pki["client_key"]
    )
    server = abp_server_factory(
        "--tls-cert", str(pki["server"]), "--tls-key", str(pki["server_key"]),
        "--tls-client-ca", str(pki["ca"]), credentials=mtls.credentials(),
    )
    assert server.url.startswith("https://")
    state, goal = random_observation(np.random.default_rng(12))
    with PolicyClient(server.url, tls=mtls, timeout=CALL_TIMEOUT_S) as c:
        assert_oracle(c.predict(state, extras={"goal": goal}), state, goal)
        with c.stream() as session:
            assert_oracle(session.predict(state, extras={"goal": goal}), state, goal)
    # Trusting the CA (path, or PEM bytes) but presenting no certificate: the handshake fails.
    for tls in (pki["ca"], pki["ca"].read_bytes()):
        with PolicyClient(server.url, tls=tls, timeout=CALL_TIMEOUT_S) as c:
            with pytest.raises(PolicyError) as err:
                c.spec()
        assert err.value.code == grpc.StatusCode.UNAVAILABLE, err.value
    # Plaintext to a TLS server fails too.
    with PolicyClient(f"http://{server.grpc_addr}", timeout=CALL_TIMEOUT_S) as c, pytest.raises(PolicyError):
        c.spec()


def test_tls_server_name_override(abp_server_factory: ServerFactory, pki: dict[str, Path]) -> None:
    server = abp_server_factory(
        "--tls-cert", str(pki["server"]), "--tls-key", str(pki["server_key"]),
        credentials=TlsConfig(root_certificates=pki["ca"]).credentials(),
    )
    ok = TlsConfig(root_certificates=pki["ca"], server_name="localhost")
    with PolicyClient(server.url, tls=ok, timeout=CALL_TIMEOUT_S) as c:
        assert c.spec().model_name == POLICY["name"]
    wrong = TlsConfig(root_certificates=pki["ca"], server_name="robot.example")
    with PolicyClient(server.url, tls=wrong, timeout=CALL_TIMEOUT_S) as c, pytest.raises(PolicyError) as err:
        c.spec()
    assert err.value.code == grpc.StatusCode.UNAVAILABLE


# --- request building without a server ----------------------------------------------------------


def _camera_spec(state_history: int) -> PolicySpec:
    """A made-up spec with one camera, no extras, and the given state history."""
    return PolicySpec(
        model_name="cam", model_version="0", action_dim=2, action_names=("a", "b"),
        spline=SplineSpec(3, 4, 1, 3, np.zeros(8)), control_rate_hz=10.0,
        observation=ObservationSpec(state_dim=3, state_history=state_history,
                                    cameras=(CameraSpec("front", 4, 2),), extras=()),
        refit_dims=(0,), default_steps=5, ccr=CcrDefaults(2, 0.1),
        action_min=np.zeros(2), action_max=np.ones(2), max_request_bytes=200,
    )


def test_build_request_encodes_rgb8_and_jpeg_and_a_single_state_row() -> None:
    spec = _camera_spec(state_history=1)
    rgb = np.arange(2 * 4 * 3, dtype=np.uint8).reshape(2, 4, 3)
    req = build_request(spec, [1.0, 2.0, 3.0], images={"front": rgb}, seed=5, steps=2, request_id=9)
    assert list(req.state) == [1.0, 2.0, 3.0]
    assert (req.request_id, req.seed, req.steps) == (9, 5, 2)
    img = req.images[0]
    assert (img.name, img.width, img.height, img.encoding) == ("front", 4, 2, policy_pb2.IMAGE_ENCODING_RGB8)
    assert img.data == rgb.tobytes()  # rows top to bottom, RGB interleaved
    jpeg = b"\xff\xd8\xff\xe0 not decoded by the client"
    req = build_request(spec, np.ones((1, 3)), images={"front": jpeg})
    assert (req.images[0].encoding, req.images[0].data) == (policy_pb2.IMAGE_ENCODING_JPEG, jpeg)
    assert not req.HasField("seed") and not req.HasField("steps")


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((4, 2, 3), np.uint8), "expected height x width x 3 = (2, 4, 3)"),
        (np.zeros((2, 4, 3), np.float32), "dtype float32, expected uint8"),
        (b"PNG...", "do not start with FF D8"),
    ],
)
def test_build_request_refuses_bad_images(image: object, message: str) -> None:
    with pytest.raises(ValueError) as err:
        build_request(_camera_spec(1), np.ones(3), images={"front": image})  # type: ignore[dict-item]
    assert message in str(err.value)


def test_build_request_refuses_a_request_over_max_request_bytes() -> None:
    big = b"\xff\xd8" + bytes(500)
    with pytest.raises(ValueError, match="over the server's max_request_bytes 200"):
        build_request(_camera_spec(1), np.ones(3), images={"front": big})


@pytest.mark.parametrize(
    ("url", "tls", "message"),
    [
        ("ftp://h:1", None, "scheme must be http or https"),
        ("http://h:1/path", None, "expected host:port"),
        ("http://h:1", True, "asks for plaintext"),
        ("https://h:1", False, "asks for TLS"),
    ],
)
def test_bad_url_or_tls_combination_is_a_value_error(url: str, tls: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PolicyClient(url, tls=tls)  # type: ignore[arg-type]
