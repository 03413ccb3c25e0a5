from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ImageEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    IMAGE_ENCODING_UNSPECIFIED: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_RGB8: _ClassVar[ImageEncoding]
    IMAGE_ENCODING_JPEG: _ClassVar[ImageEncoding]
IMAGE_ENCODING_UNSPECIFIED: ImageEncoding
IMAGE_ENCODING_RGB8: ImageEncoding
IMAGE_ENCODING_JPEG: ImageEncoding

class GetPolicySpecRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class PolicySpec(_message.Message):
    __slots__ = ("model_name", "model_version", "action_dim", "action_names", "spline", "control_rate_hz", "observation", "refit_dims", "default_steps", "ccr", "action_min", "action_max", "max_request_bytes", "open_streams")
    MODEL_NAME_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_NAMES_FIELD_NUMBER: _ClassVar[int]
    SPLINE_FIELD_NUMBER: _ClassVar[int]
    CONTROL_RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    REFIT_DIMS_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_STEPS_FIELD_NUMBER: _ClassVar[int]
    CCR_FIELD_NUMBER: _ClassVar[int]
    ACTION_MIN_FIELD_NUMBER: _ClassVar[int]
    ACTION_MAX_FIELD_NUMBER: _ClassVar[int]
    MAX_REQUEST_BYTES_FIELD_NUMBER: _ClassVar[int]
    OPEN_STREAMS_FIELD_NUMBER: _ClassVar[int]
    model_name: str
    model_version: str
    action_dim: int
    action_names: _containers.RepeatedScalarFieldContainer[str]
    spline: SplineSpec
    control_rate_hz: float
    observation: ObservationSpec
    refit_dims: _containers.RepeatedScalarFieldContainer[int]
    default_steps: int
    ccr: CcrDefaults
    action_min: _containers.RepeatedScalarFieldContainer[float]
    action_max: _containers.RepeatedScalarFieldContainer[float]
    max_request_bytes: int
    open_streams: int
    def __init__(self, model_name: _Optional[str] = ..., model_version: _Optional[str] = ..., action_dim: _Optional[int] = ..., action_names: _Optional[_Iterable[str]] = ..., spline: _Optional[_Union[SplineSpec, _Mapping]] = ..., control_rate_hz: _Optional[float] = ..., observation: _Optional[_Union[ObservationSpec, _Mapping]] = ..., refit_dims: _Optional[_Iterable[int]] = ..., default_steps: _Optional[int] = ..., ccr: _Optional[_Union[CcrDefaults, _Mapping]] = ..., action_min: _Optional[_Iterable[float]] = ..., action_max: _Optional[_Iterable[float]] = ..., max_request_bytes: _Optional[int] = ..., open_streams: _Optional[int] = ...) -> None: ...

class SplineSpec(_message.Message):
    __slots__ = ("degree", "num_control_points", "history_steps", "horizon_steps", "knots")
    DEGREE_FIELD_NUMBER: _ClassVar[int]
    NUM_CONTROL_POINTS_FIELD_NUMBER: _ClassVar[int]
    HISTORY_STEPS_FIELD_NUMBER: _ClassVar[int]
    HORIZON_STEPS_FIELD_NUMBER: _ClassVar[int]
    KNOTS_FIELD_NUMBER: _ClassVar[int]
    degree: int
    num_control_points: int
    history_steps: int
    horizon_steps: int
    knots: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, degree: _Optional[int] = ..., num_control_points: _Optional[int] = ..., history_steps: _Optional[int] = ..., horizon_steps: _Optional[int] = ..., knots: _Optional[_Iterable[float]] = ...) -> None: ...

class ObservationSpec(_message.Message):
    __slots__ = ("state_dim", "state_history", "cameras", "extras")
    STATE_DIM_FIELD_NUMBER: _ClassVar[int]
    STATE_HISTORY_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    EXTRAS_FIELD_NUMBER: _ClassVar[int]
    state_dim: int
    state_history: int
    cameras: _containers.RepeatedCompositeFieldContainer[CameraSpec]
    extras: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    def __init__(self, state_dim: _Optional[int] = ..., state_history: _Optional[int] = ..., cameras: _Optional[_Iterable[_Union[CameraSpec, _Mapping]]] = ..., extras: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ...) -> None: ...

class CameraSpec(_message.Message):
    __slots__ = ("name", "width", "height")
    NAME_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    name: str
    width: int
    height: int
    def __init__(self, name: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class TensorSpec(_message.Message):
    __slots__ = ("name", "shape")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, name: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class CcrDefaults(_message.Message):
    __slots__ = ("n_free", "last_point_weight")
    N_FREE_FIELD_NUMBER: _ClassVar[int]
    LAST_POINT_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    n_free: int
    last_point_weight: float
    def __init__(self, n_free: _Optional[int] = ..., last_point_weight: _Optional[float] = ...) -> None: ...

class PredictRequest(_message.Message):
    __slots__ = ("request_id", "state", "images", "extras", "seed", "steps")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    EXTRAS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    state: _containers.RepeatedScalarFieldContainer[float]
    images: _containers.RepeatedCompositeFieldContainer[CameraImage]
    extras: _containers.RepeatedCompositeFieldContainer[NamedTensor]
    seed: int
    steps: int
    def __init__(self, request_id: _Optional[int] = ..., state: _Optional[_Iterable[float]] = ..., images: _Optional[_Iterable[_Union[CameraImage, _Mapping]]] = ..., extras: _Optional[_Iterable[_Union[NamedTensor, _Mapping]]] = ..., seed: _Optional[int] = ..., steps: _Optional[int] = ...) -> None: ...

class CameraImage(_message.Message):
    __slots__ = ("name", "width", "height", "encoding", "data")
    NAME_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    name: str
    width: int
    height: int
    encoding: ImageEncoding
    data: bytes
    def __init__(self, name: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., encoding: _Optional[_Union[ImageEncoding, str]] = ..., data: _Optional[bytes] = ...) -> None: ...

class NamedTensor(_message.Message):
    __slots__ = ("name", "shape", "data")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    name: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, name: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[_Iterable[float]] = ...) -> None: ...

class PredictResponse(_message.Message):
    __slots__ = ("request_id", "control_points", "error", "model_version", "timings", "stream_ending", "advised_interval_ms")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    CONTROL_POINTS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    STREAM_ENDING_FIELD_NUMBER: _ClassVar[int]
    ADVISED_INTERVAL_MS_FIELD_NUMBER: _ClassVar[int]
    request_id: int
    control_points: ControlPoints
    error: PredictError
    model_version: str
    timings: ServerTimings
    stream_ending: bool
    advised_interval_ms: int
    def __init__(self, request_id: _Optional[int] = ..., control_points: _Optional[_Union[ControlPoints, _Mapping]] = ..., error: _Optional[_Union[PredictError, _Mapping]] = ..., model_version: _Optional[str] = ..., timings: _Optional[_Union[ServerTimings, _Mapping]] = ..., stream_ending: _Optional[bool] = ..., advised_interval_ms: _Optional[int] = ...) -> None: ...

class ControlPoints(_message.Message):
    __slots__ = ("num_points", "action_dim", "data")
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    num_points: int
    action_dim: int
    data: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, num_points: _Optional[int] = ..., action_dim: _Optional[int] = ..., data: _Optional[_Iterable[float]] = ...) -> None: ...

class PredictError(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class ServerTimings(_message.Message):
    __slots__ = ("queue_wait_ms", "encode_ms", "denoise_ms", "total_ms", "batch_size")
    QUEUE_WAIT_MS_FIELD_NUMBER: _ClassVar[int]
    ENCODE_MS_FIELD_NUMBER: _ClassVar[int]
    DENOISE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    queue_wait_ms: float
    encode_ms: float
    denoise_ms: float
    total_ms: float
    batch_size: int
    def __init__(self, queue_wait_ms: _Optional[float] = ..., encode_ms: _Optional[float] = ..., denoise_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., batch_size: _Optional[int] = ...) -> None: ...
