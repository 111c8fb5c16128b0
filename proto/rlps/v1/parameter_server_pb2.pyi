from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Limits(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    LIMITS_UNSPECIFIED: _ClassVar[Limits]
    CHUNK_LIMIT: _ClassVar[Limits]

class DType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DTYPE_UNSPECIFIED: _ClassVar[DType]
    FLOAT32: _ClassVar[DType]
    FLOAT64: _ClassVar[DType]
    FLOAT16: _ClassVar[DType]
    BFLOAT16: _ClassVar[DType]

class TensorRole(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PARAMETER: _ClassVar[TensorRole]
    STATISTIC: _ClassVar[TensorRole]

class UpdateKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    UPDATE_KIND_UNSPECIFIED: _ClassVar[UpdateKind]
    GRADIENT: _ClassVar[UpdateKind]
    PARAMETERS: _ClassVar[UpdateKind]
    INITIAL: _ClassVar[UpdateKind]
LIMITS_UNSPECIFIED: Limits
CHUNK_LIMIT: Limits
DTYPE_UNSPECIFIED: DType
FLOAT32: DType
FLOAT64: DType
FLOAT16: DType
BFLOAT16: DType
PARAMETER: TensorRole
STATISTIC: TensorRole
UPDATE_KIND_UNSPECIFIED: UpdateKind
GRADIENT: UpdateKind
PARAMETERS: UpdateKind
INITIAL: UpdateKind

class TensorSpec(_message.Message):
    __slots__ = ("name", "dtype", "shape", "role")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    name: str
    dtype: DType
    shape: _containers.RepeatedScalarFieldContainer[int]
    role: TensorRole
    def __init__(self, name: _Optional[str] = ..., dtype: _Optional[_Union[DType, str]] = ..., shape: _Optional[_Iterable[int]] = ..., role: _Optional[_Union[TensorRole, str]] = ...) -> None: ...

class JoinRequest(_message.Message):
    __slots__ = ("name", "tensors", "shm_probe", "shm_token")
    NAME_FIELD_NUMBER: _ClassVar[int]
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    SHM_PROBE_FIELD_NUMBER: _ClassVar[int]
    SHM_TOKEN_FIELD_NUMBER: _ClassVar[int]
    name: str
    tensors: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    shm_probe: ShmRef
    shm_token: bytes
    def __init__(self, name: _Optional[str] = ..., tensors: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ..., shm_probe: _Optional[_Union[ShmRef, _Mapping]] = ..., shm_token: _Optional[bytes] = ...) -> None: ...

class ShmRef(_message.Message):
    __slots__ = ("name", "offset", "length", "sequence")
    NAME_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    LENGTH_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    name: str
    offset: int
    length: int
    sequence: int
    def __init__(self, name: _Optional[str] = ..., offset: _Optional[int] = ..., length: _Optional[int] = ..., sequence: _Optional[int] = ...) -> None: ...

class RunSettings(_message.Message):
    __slots__ = ("barrier_size", "min_workers", "barrier_timeout_seconds", "aggregator", "h", "update_kind", "optimizer", "learning_rate", "seed", "mode")
    BARRIER_SIZE_FIELD_NUMBER: _ClassVar[int]
    MIN_WORKERS_FIELD_NUMBER: _ClassVar[int]
    BARRIER_TIMEOUT_SECONDS_FIELD_NUMBER: _ClassVar[int]
    AGGREGATOR_FIELD_NUMBER: _ClassVar[int]
    H_FIELD_NUMBER: _ClassVar[int]
    UPDATE_KIND_FIELD_NUMBER: _ClassVar[int]
    OPTIMIZER_FIELD_NUMBER: _ClassVar[int]
    LEARNING_RATE_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    barrier_size: int
    min_workers: int
    barrier_timeout_seconds: float
    aggregator: str
    h: float
    update_kind: UpdateKind
    optimizer: str
    learning_rate: float
    seed: int
    mode: str
    def __init__(self, barrier_size: _Optional[int] = ..., min_workers: _Optional[int] = ..., barrier_timeout_seconds: _Optional[float] = ..., aggregator: _Optional[str] = ..., h: _Optional[float] = ..., update_kind: _Optional[_Union[UpdateKind, str]] = ..., optimizer: _Optional[str] = ..., learning_rate: _Optional[float] = ..., seed: _Optional[int] = ..., mode: _Optional[str] = ...) -> None: ...

class JoinResponse(_message.Message):
    __slots__ = ("worker_id", "worker_index", "settings", "tensors", "needs_initial_weights", "version", "shm", "session_socket", "session_port")
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    WORKER_INDEX_FIELD_NUMBER: _ClassVar[int]
    SETTINGS_FIELD_NUMBER: _ClassVar[int]
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    NEEDS_INITIAL_WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    SHM_FIELD_NUMBER: _ClassVar[int]
    SESSION_SOCKET_FIELD_NUMBER: _ClassVar[int]
    SESSION_PORT_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    worker_index: int
    settings: RunSettings
    tensors: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    needs_initial_weights: bool
    version: int
    shm: bool
    session_socket: str
    session_port: int
    def __init__(self, worker_id: _Optional[str] = ..., worker_index: _Optional[int] = ..., settings: _Optional[_Union[RunSettings, _Mapping]] = ..., tensors: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ..., needs_initial_weights: _Optional[bool] = ..., version: _Optional[int] = ..., shm: _Optional[bool] = ..., session_socket: _Optional[str] = ..., session_port: _Optional[int] = ...) -> None: ...

class LeaveRequest(_message.Message):
    __slots__ = ("worker_id",)
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    def __init__(self, worker_id: _Optional[str] = ...) -> None: ...

class LeaveResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class PushHeader(_message.Message):
    __slots__ = ("worker_id", "version", "reward", "loss", "num_samples", "kind", "tensors", "env_steps", "total_bytes", "shm", "data", "metrics")
    class MetricsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    LOSS_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    SHM_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    version: int
    reward: float
    loss: float
    num_samples: int
    kind: UpdateKind
    tensors: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    env_steps: int
    total_bytes: int
    shm: ShmRef
    data: bytes
    metrics: _containers.ScalarMap[str, float]
    def __init__(self, worker_id: _Optional[str] = ..., version: _Optional[int] = ..., reward: _Optional[float] = ..., loss: _Optional[float] = ..., num_samples: _Optional[int] = ..., kind: _Optional[_Union[UpdateKind, str]] = ..., tensors: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ..., env_steps: _Optional[int] = ..., total_bytes: _Optional[int] = ..., shm: _Optional[_Union[ShmRef, _Mapping]] = ..., data: _Optional[bytes] = ..., metrics: _Optional[_Mapping[str, float]] = ...) -> None: ...

class PushChunk(_message.Message):
    __slots__ = ("header", "data")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    header: PushHeader
    data: bytes
    def __init__(self, header: _Optional[_Union[PushHeader, _Mapping]] = ..., data: _Optional[bytes] = ...) -> None: ...

class PushResponse(_message.Message):
    __slots__ = ("round", "next_version", "duplicate")
    ROUND_FIELD_NUMBER: _ClassVar[int]
    NEXT_VERSION_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    round: int
    next_version: int
    duplicate: bool
    def __init__(self, round: _Optional[int] = ..., next_version: _Optional[int] = ..., duplicate: _Optional[bool] = ...) -> None: ...

class PullRequest(_message.Message):
    __slots__ = ("worker_id", "min_version", "shm", "inline")
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    MIN_VERSION_FIELD_NUMBER: _ClassVar[int]
    SHM_FIELD_NUMBER: _ClassVar[int]
    INLINE_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    min_version: int
    shm: bool
    inline: bool
    def __init__(self, worker_id: _Optional[str] = ..., min_version: _Optional[int] = ..., shm: _Optional[bool] = ..., inline: _Optional[bool] = ...) -> None: ...

class PullHeader(_message.Message):
    __slots__ = ("version", "tensors", "total_bytes", "shm", "data")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    TENSORS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    SHM_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    version: int
    tensors: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    total_bytes: int
    shm: ShmRef
    data: bytes
    def __init__(self, version: _Optional[int] = ..., tensors: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ..., total_bytes: _Optional[int] = ..., shm: _Optional[_Union[ShmRef, _Mapping]] = ..., data: _Optional[bytes] = ...) -> None: ...

class PullChunk(_message.Message):
    __slots__ = ("header", "data")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    header: PullHeader
    data: bytes
    def __init__(self, header: _Optional[_Union[PullHeader, _Mapping]] = ..., data: _Optional[bytes] = ...) -> None: ...

class SessionRequest(_message.Message):
    __slots__ = ("push", "data", "pull", "exchange")
    PUSH_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    PULL_FIELD_NUMBER: _ClassVar[int]
    EXCHANGE_FIELD_NUMBER: _ClassVar[int]
    push: PushHeader
    data: bytes
    pull: PullRequest
    exchange: PushHeader
    def __init__(self, push: _Optional[_Union[PushHeader, _Mapping]] = ..., data: _Optional[bytes] = ..., pull: _Optional[_Union[PullRequest, _Mapping]] = ..., exchange: _Optional[_Union[PushHeader, _Mapping]] = ...) -> None: ...

class SessionError(_message.Message):
    __slots__ = ("code", "message", "reason")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    reason: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ..., reason: _Optional[str] = ...) -> None: ...

class SessionResponse(_message.Message):
    __slots__ = ("weights", "data", "ack", "error", "exchanged")
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    ACK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    EXCHANGED_FIELD_NUMBER: _ClassVar[int]
    weights: PullHeader
    data: bytes
    ack: PushResponse
    error: SessionError
    exchanged: Exchanged
    def __init__(self, weights: _Optional[_Union[PullHeader, _Mapping]] = ..., data: _Optional[bytes] = ..., ack: _Optional[_Union[PushResponse, _Mapping]] = ..., error: _Optional[_Union[SessionError, _Mapping]] = ..., exchanged: _Optional[_Union[Exchanged, _Mapping]] = ...) -> None: ...

class Exchanged(_message.Message):
    __slots__ = ("ack", "weights")
    ACK_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    ack: PushResponse
    weights: PullHeader
    def __init__(self, ack: _Optional[_Union[PushResponse, _Mapping]] = ..., weights: _Optional[_Union[PullHeader, _Mapping]] = ...) -> None: ...

class StatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class WorkerWeight(_message.Message):
    __slots__ = ("worker_id", "worker_index", "weight", "reward", "loss", "num_samples")
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    WORKER_INDEX_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    LOSS_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    worker_index: int
    weight: float
    reward: float
    loss: float
    num_samples: int
    def __init__(self, worker_id: _Optional[str] = ..., worker_index: _Optional[int] = ..., weight: _Optional[float] = ..., reward: _Optional[float] = ..., loss: _Optional[float] = ..., num_samples: _Optional[int] = ...) -> None: ...

class WorkerInfo(_message.Message):
    __slots__ = ("worker_id", "worker_index", "name", "active", "last_pushed_version", "seconds_since_push", "pushes", "times_dropped")
    WORKER_ID_FIELD_NUMBER: _ClassVar[int]
    WORKER_INDEX_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_FIELD_NUMBER: _ClassVar[int]
    LAST_PUSHED_VERSION_FIELD_NUMBER: _ClassVar[int]
    SECONDS_SINCE_PUSH_FIELD_NUMBER: _ClassVar[int]
    PUSHES_FIELD_NUMBER: _ClassVar[int]
    TIMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    worker_id: str
    worker_index: int
    name: str
    active: bool
    last_pushed_version: int
    seconds_since_push: float
    pushes: int
    times_dropped: int
    def __init__(self, worker_id: _Optional[str] = ..., worker_index: _Optional[int] = ..., name: _Optional[str] = ..., active: _Optional[bool] = ..., last_pushed_version: _Optional[int] = ..., seconds_since_push: _Optional[float] = ..., pushes: _Optional[int] = ..., times_dropped: _Optional[int] = ...) -> None: ...

class StatusResponse(_message.Message):
    __slots__ = ("round", "version", "active_workers", "settings", "workers", "last_round", "pushes_in_round", "initialized", "rounds_completed", "stragglers_dropped", "uptime_seconds", "last_round_metrics")
    class LastRoundMetricsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    ROUND_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    ACTIVE_WORKERS_FIELD_NUMBER: _ClassVar[int]
    SETTINGS_FIELD_NUMBER: _ClassVar[int]
    WORKERS_FIELD_NUMBER: _ClassVar[int]
    LAST_ROUND_FIELD_NUMBER: _ClassVar[int]
    PUSHES_IN_ROUND_FIELD_NUMBER: _ClassVar[int]
    INITIALIZED_FIELD_NUMBER: _ClassVar[int]
    ROUNDS_COMPLETED_FIELD_NUMBER: _ClassVar[int]
    STRAGGLERS_DROPPED_FIELD_NUMBER: _ClassVar[int]
    UPTIME_SECONDS_FIELD_NUMBER: _ClassVar[int]
    LAST_ROUND_METRICS_FIELD_NUMBER: _ClassVar[int]
    round: int
    version: int
    active_workers: int
    settings: RunSettings
    workers: _containers.RepeatedCompositeFieldContainer[WorkerInfo]
    last_round: _containers.RepeatedCompositeFieldContainer[WorkerWeight]
    pushes_in_round: int
    initialized: bool
    rounds_completed: int
    stragglers_dropped: int
    uptime_seconds: float
    last_round_metrics: _containers.ScalarMap[str, float]
    def __init__(self, round: _Optional[int] = ..., version: _Optional[int] = ..., active_workers: _Optional[int] = ..., settings: _Optional[_Union[RunSettings, _Mapping]] = ..., workers: _Optional[_Iterable[_Union[WorkerInfo, _Mapping]]] = ..., last_round: _Optional[_Iterable[_Union[WorkerWeight, _Mapping]]] = ..., pushes_in_round: _Optional[int] = ..., initialized: _Optional[bool] = ..., rounds_completed: _Optional[int] = ..., stragglers_dropped: _Optional[int] = ..., uptime_seconds: _Optional[float] = ..., last_round_metrics: _Optional[_Mapping[str, float]] = ...) -> None: ...
