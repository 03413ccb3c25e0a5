"""The client against a fake policy server on loopback that answers the worst it can.

Every malformed spec or answer must become a PolicyError naming what was wrong (never a crash, a hang,
or control points a robot would act on): wrong shapes, NaN, an inconsistent spec, answers out of step
on a stream, a stream that ends or never answers, an oversized message, unknown status codes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures

import grpc
import numpy as np
import pytest

from abpolicy import PolicyClient, PolicyError
from abpolicy.v1 import policy_pb2

N, D, P, H = 8, 7, 8, 32


def good_spec() -> policy_pb2.PolicySpec:
    """A spec the oracle could serve (DESIGN.md's oracle shapes), to be broken one field at a time."""
    knots = [0.0] * 3 + list(np.linspace(0.0, P + H - 1.0, N - 3 + 1)) + [P + H - 1.0] * 3
    return policy_pb2.PolicySpec(
        model_name="fake",
        model_version="6.6.6",
        action_dim=D,
        action_names=[f"j{i}" for i in range(D)],
        spline=policy_pb2.SplineSpec(degree=3, num_control_points=N, history_steps=P, horizon_steps=H, knots=knots),
        control_rate_hz=30.0,
        observation=policy_pb2.ObservationSpec(state_dim=D, state_history=1),
        refit_dims=list(range(6)),
        default_steps=10,
        ccr=policy_pb2.CcrDefaults(n_free=4, last_point_weight=0.05),
        action_min=[-2.0] * D,
        action_max=[2.0] * D,
        max_request_bytes=1 << 20,
    )


def answer(request_id: int, data: list[float] | None = None, n: int = N, d: int = D) -> policy_pb2.PredictResponse:
    """A response with `n x d` control points (zeros unless `data` is given)."""
    values = [0.0] * (n * d) if data is None else data
    return policy_pb2.PredictResponse(
        request_id=request_id,
        control_points=policy_pb2.ControlPoints(num_points=n, action_dim=d, data=values),
        model_version="6.6.6",
    )


class Fake:
    """A scripted server: `spec` is served as is; `reply(request)` makes each unary or stream answer
    (None: send nothing for this request; a callable may sleep or raise)."""

    def __init__(self) -> None:
        self.spec = good_spec()
        self.reply: Callable[[policy_pb2.PredictRequest], policy_pb2.PredictResponse | None] = lambda r: answer(r.request_id)
        self.end_stream_after = -1  # end the stream (OK status) after this many requests; -1 never

    def spec_call(self, request, context):
        return self.spec

    def predict_call(self, request, context):
        return self.reply(request)

    def stream_call(self, request_iterator, context):
        for i, request in enumerate(request_iterator):
            if i == self.end_stream_after:
                return
            response = self.reply(request)
            if response is not None:
                yield response


def handlers(fake: Fake) -> grpc.GenericRpcHandler:
    """The `abpolicy.v1.PolicyService` methods served by `fake` (the package ships client stubs only)."""
    request, response = policy_pb2.PredictRequest, policy_pb2.PredictResponse
    return grpc.method_handlers_generic_handler(
        "abpolicy.v1.PolicyService",
        {
            "GetPolicySpec": grpc.unary_unary_rpc_method_handler(
                fake.spec_call,
                request_deserializer=policy_pb2.GetPolicySpecRequest.FromString,
                response_serializer=policy_pb2.PolicySpec.SerializeToString,
            ),
            "Predict": grpc.unary_unary_rpc_method_handler(
                fake.predict_call, request_deserializer=request.FromString, response_serializer=response.SerializeToString
            ),
            "StreamPredict": grpc.stream_stream_rpc_method_handler(
                fake.stream_call, request_deserializer=request.FromString, response_serializer=response.SerializeToString
            ),
        },
    )


@pytest.fixture
def fake() -> Iterator[tuple[Fake, str]]:
    servicer = Fake()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    server.add_generic_rpc_handlers((handlers(servicer),))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield servicer, f"http://127.0.0.1:{port}"
    server.stop(grace=None)


STATE = np.zeros(D)


def test_the_good_fake_is_served(fake: tuple[Fake, str]) -> None:
    servicer, url = fake
    with PolicyClient(url, timeout=5) as client:
        assert client.predict(STATE).control_points.shape == (N, D)


@pytest.mark.parametrize(
    "break_spec,message",
    [
        (lambda s: s.spline.knots.pop(), "knot vector"),
        (lambda s: s.spline.knots.__setitem__(5, float("nan")), "knot vector"),
        (lambda s: setattr(s, "action_dim", 0), "action_dim 0"),
        (lambda s: s.action_names.pop(), "action names"),
        (lambda s: setattr(s.spline, "degree", 40), "degree 40"),
        (lambda s: setattr(s.spline, "horizon_steps", 0), "chunk of"),
        (lambda s: setattr(s, "control_rate_hz", float("inf")), "control rate"),
        (lambda s: setattr(s, "control_rate_hz", -30.0), "control rate"),
        (lambda s: s.refit_dims.append(D), "refit_dims"),
        (lambda s: s.action_min.pop(), "action bounds"),
        (lambda s: setattr(s.ccr, "n_free", N + 1), "CCR n_free"),
        (lambda s: setattr(s.ccr, "last_point_weight", float("nan")), "CCR"),
        (lambda s: setattr(s.observation, "state_dim", 0), "state"),
        (lambda s: s.observation.cameras.add(name="front", width=0, height=96), "camera"),
    ],
)
def test_an_inconsistent_spec_is_data_loss(fake: tuple[Fake, str], break_spec, message: str) -> None:
    servicer, url = fake
    break_spec(servicer.spec)
    with PolicyClient(url, timeout=5) as client:
        with pytest.raises(PolicyError, match=message) as err:
            client.spec()
        assert err.value.code == grpc.StatusCode.DATA_LOSS


@pytest.mark.parametrize(
    "bad,message",
    [
        (lambda r: answer(r.request_id, n=N - 1), "control points 7x7"),
        (lambda r: answer(r.request_id, d=D + 1), "control points 8x8"),
        (lambda r: answer(r.request_id, data=[0.0] * (N * D - 1)), "55 values"),
        (lambda r: answer(r.request_id, data=[float("nan")] + [0.0] * (N * D - 1)), "non-finite"),
        (lambda r: answer(r.request_id, data=[float("inf")] * (N * D)), "non-finite"),
        (lambda r: policy_pb2.PredictResponse(request_id=r.request_id), "control points 0x0"),
    ],
)
def test_a_malformed_answer_is_data_loss_on_unary_and_stream(fake: tuple[Fake, str], bad, message: str) -> None:
    servicer, url = fake
    servicer.reply = bad
    with PolicyClient(url, timeout=5) as client:
        with pytest.raises(PolicyError, match=message) as err:
            client.predict(STATE)
        assert err.value.code == grpc.StatusCode.DATA_LOSS
        with client.stream() as stream:
            with pytest.raises(PolicyError, match=message):
                stream.predict(STATE)


def test_an_answer_out_of_step_cancels_the_stream(fake: tuple[Fake, str]) -> None:
    servicer, url = fake
    servicer.reply = lambda r: answer(r.request_id + 5)
    with PolicyClient(url, timeout=5) as client, client.stream() as stream:
        with pytest.raises(PolicyError, match="out of step") as err:
            stream.predict(STATE)
        assert err.value.code == grpc.StatusCode.DATA_LOSS
        with pytest.raises(PolicyError):
            stream.predict(STATE)  # stays failed: a new stream is the way on


def test_a_stream_the_server_ends_early_is_unavailable(fake: tuple[Fake, str]) -> None:
    servicer, url = fake
    servicer.end_stream_after = 2
    with PolicyClient(url, timeout=5) as client, client.stream() as stream:
        stream.predict(STATE)
        stream.predict(STATE)
        with pytest.raises(PolicyError, match="ended the stream"):
            stream.predict(STATE)


def test_a_server_that_never_answers_is_a_deadline_not_a_hang(fake: tuple[Fake, str]) -> None:
    servicer, url = fake
    servicer.reply = lambda r: None
    with PolicyClient(url, timeout=5) as client, client.stream() as stream:
        start = time.monotonic()
        with pytest.raises(PolicyError) as err:
            stream.predict(STATE, timeout=0.3)
        assert err.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert time.monotonic() - start < 3.0


def test_a_slow_unary_answer_is_a_deadline(fake: tuple[Fake, str]) -> None:
    servicer, url = fake
    release = threading.Event()

    def slow(request):
        release.wait(5.0)
        return answer(request.request_id)

    servicer.reply = slow
    with PolicyClient(url, timeout=0.3) as client:
        try:
            with pytest.raises(PolicyError) as err:
                client.predict(STATE)
            assert err.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        finally:
            release.set()


def test_an_oversized_answer_is_refused_by_the_transport(fake: tuple[Fake, str]) -> None:
    servicer, url = fake
    # 8 MB of floats: over gRPC's default 4 MiB receive limit, so it never reaches numpy.
    servicer.reply = lambda r: answer(r.request_id, data=[0.0] * (2 << 20), n=N, d=D)
    with PolicyClient(url, timeout=5) as client:
        with pytest.raises(PolicyError) as err:
            client.predict(STATE)
        assert err.value.code == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_an_error_answer_with_an_unknown_code_is_unknown(fake: tuple[Fake, str]) -> None:
    servicer, url = fake
    servicer.reply = lambda r: policy_pb2.PredictResponse(
        request_id=r.request_id, error=policy_pb2.PredictError(code=999, message="\x00garbage\xff")
    )
    with PolicyClient(url, timeout=5) as client, client.stream() as stream:
        with pytest.raises(PolicyError, match="garbage") as err:
            stream.predict(STATE)
        assert err.value.code == grpc.StatusCode.UNKNOWN
        servicer.reply = lambda r: answer(r.request_id)
        assert stream.predict(STATE).control_points.shape == (N, D)  # the stream goes on
