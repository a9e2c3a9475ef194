from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class RingMethod(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RING_METHOD_AUTO: _ClassVar[RingMethod]
    RING_METHOD_FIELD: _ClassVar[RingMethod]
    RING_METHOD_ORDER: _ClassVar[RingMethod]
    RING_METHOD_GEOMETRY: _ClassVar[RingMethod]

class FrameStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRAME_STATUS_UNSPECIFIED: _ClassVar[FrameStatus]
    FRAME_STATUS_OK: _ClassVar[FrameStatus]
    FRAME_STATUS_DROPPED: _ClassVar[FrameStatus]
    FRAME_STATUS_INVALID_ARGUMENT: _ClassVar[FrameStatus]
    FRAME_STATUS_DEADLINE_EXCEEDED: _ClassVar[FrameStatus]
    FRAME_STATUS_INTERNAL: _ClassVar[FrameStatus]
RING_METHOD_AUTO: RingMethod
RING_METHOD_FIELD: RingMethod
RING_METHOD_ORDER: RingMethod
RING_METHOD_GEOMETRY: RingMethod
FRAME_STATUS_UNSPECIFIED: FrameStatus
FRAME_STATUS_OK: FrameStatus
FRAME_STATUS_DROPPED: FrameStatus
FRAME_STATUS_INVALID_ARGUMENT: FrameStatus
FRAME_STATUS_DEADLINE_EXCEEDED: FrameStatus
FRAME_STATUS_INTERNAL: FrameStatus

class DetectRequest(_message.Message):
    __slots__ = ("frame_id", "timestamp_ns", "points", "fields", "intensity_scale", "ring_method", "min_scores")
    class MinScoresEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    INTENSITY_SCALE_FIELD_NUMBER: _ClassVar[int]
    RING_METHOD_FIELD_NUMBER: _ClassVar[int]
    MIN_SCORES_FIELD_NUMBER: _ClassVar[int]
    frame_id: str
    timestamp_ns: int
    points: bytes
    fields: _containers.RepeatedScalarFieldContainer[str]
    intensity_scale: float
    ring_method: RingMethod
    min_scores: _containers.ScalarMap[str, float]
    def __init__(self, frame_id: _Optional[str] = ..., timestamp_ns: _Optional[int] = ..., points: _Optional[bytes] = ..., fields: _Optional[_Iterable[str]] = ..., intensity_scale: _Optional[float] = ..., ring_method: _Optional[_Union[RingMethod, str]] = ..., min_scores: _Optional[_Mapping[str, float]] = ...) -> None: ...

class Detection(_message.Message):
    __slots__ = ("label", "score", "probability", "center_x", "center_y", "z", "length", "width", "height", "heading", "corners", "sigma", "variance", "component", "num_points")
    LABEL_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    PROBABILITY_FIELD_NUMBER: _ClassVar[int]
    CENTER_X_FIELD_NUMBER: _ClassVar[int]
    CENTER_Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    LENGTH_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    HEADING_FIELD_NUMBER: _ClassVar[int]
    CORNERS_FIELD_NUMBER: _ClassVar[int]
    SIGMA_FIELD_NUMBER: _ClassVar[int]
    VARIANCE_FIELD_NUMBER: _ClassVar[int]
    COMPONENT_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    label: str
    score: float
    probability: float
    center_x: float
    center_y: float
    z: float
    length: float
    width: float
    height: float
    heading: float
    corners: _containers.RepeatedScalarFieldContainer[float]
    sigma: float
    variance: float
    component: int
    num_points: int
    def __init__(self, label: _Optional[str] = ..., score: _Optional[float] = ..., probability: _Optional[float] = ..., center_x: _Optional[float] = ..., center_y: _Optional[float] = ..., z: _Optional[float] = ..., length: _Optional[float] = ..., width: _Optional[float] = ..., height: _Optional[float] = ..., heading: _Optional[float] = ..., corners: _Optional[_Iterable[float]] = ..., sigma: _Optional[float] = ..., variance: _Optional[float] = ..., component: _Optional[int] = ..., num_points: _Optional[int] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("decode_ms", "range_image_ms", "network_ms", "postprocess_ms", "total_ms", "queue_ms")
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    RANGE_IMAGE_MS_FIELD_NUMBER: _ClassVar[int]
    NETWORK_MS_FIELD_NUMBER: _ClassVar[int]
    POSTPROCESS_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    decode_ms: float
    range_image_ms: float
    network_ms: float
    postprocess_ms: float
    total_ms: float
    queue_ms: float
    def __init__(self, decode_ms: _Optional[float] = ..., range_image_ms: _Optional[float] = ..., network_ms: _Optional[float] = ..., postprocess_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., queue_ms: _Optional[float] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "version", "classes", "score", "flip_average", "min_scores", "heading_period_rad", "precision", "training_digest", "postprocess_overrides", "surround")
    class MinScoresEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    class HeadingPeriodRadEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    CLASSES_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    FLIP_AVERAGE_FIELD_NUMBER: _ClassVar[int]
    MIN_SCORES_FIELD_NUMBER: _ClassVar[int]
    HEADING_PERIOD_RAD_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    TRAINING_DIGEST_FIELD_NUMBER: _ClassVar[int]
    POSTPROCESS_OVERRIDES_FIELD_NUMBER: _ClassVar[int]
    SURROUND_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    classes: _containers.RepeatedScalarFieldContainer[str]
    score: str
    flip_average: bool
    min_scores: _containers.ScalarMap[str, float]
    heading_period_rad: _containers.ScalarMap[str, float]
    precision: str
    training_digest: str
    postprocess_overrides: _containers.RepeatedScalarFieldContainer[str]
    surround: bool
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., classes: _Optional[_Iterable[str]] = ..., score: _Optional[str] = ..., flip_average: _Optional[bool] = ..., min_scores: _Optional[_Mapping[str, float]] = ..., heading_period_rad: _Optional[_Mapping[str, float]] = ..., precision: _Optional[str] = ..., training_digest: _Optional[str] = ..., postprocess_overrides: _Optional[_Iterable[str]] = ..., surround: _Optional[bool] = ...) -> None: ...

class DetectResponse(_message.Message):
    __slots__ = ("frame_id", "timestamp_ns", "status", "message", "detections", "timings", "model", "num_points", "ring_method", "dropped_frames", "truncated")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    RING_METHOD_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FRAMES_FIELD_NUMBER: _ClassVar[int]
    TRUNCATED_FIELD_NUMBER: _ClassVar[int]
    frame_id: str
    timestamp_ns: int
    status: FrameStatus
    message: str
    detections: _containers.RepeatedCompositeFieldContainer[Detection]
    timings: Timings
    model: ModelInfo
    num_points: int
    ring_method: str
    dropped_frames: int
    truncated: bool
    def __init__(self, frame_id: _Optional[str] = ..., timestamp_ns: _Optional[int] = ..., status: _Optional[_Union[FrameStatus, str]] = ..., message: _Optional[str] = ..., detections: _Optional[_Iterable[_Union[Detection, _Mapping]]] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ..., model: _Optional[_Union[ModelInfo, _Mapping]] = ..., num_points: _Optional[int] = ..., ring_method: _Optional[str] = ..., dropped_frames: _Optional[int] = ..., truncated: _Optional[bool] = ...) -> None: ...

class GetModelRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GetModelResponse(_message.Message):
    __slots__ = ("model", "components_per_class", "image_height", "image_width", "image_fov", "sensor", "exported_at", "providers", "max_detections", "max_points", "max_message_bytes", "stream_policy", "stream_queue_size", "request_timeout_s", "view")
    MODEL_FIELD_NUMBER: _ClassVar[int]
    COMPONENTS_PER_CLASS_FIELD_NUMBER: _ClassVar[int]
    IMAGE_HEIGHT_FIELD_NUMBER: _ClassVar[int]
    IMAGE_WIDTH_FIELD_NUMBER: _ClassVar[int]
    IMAGE_FOV_FIELD_NUMBER: _ClassVar[int]
    SENSOR_FIELD_NUMBER: _ClassVar[int]
    EXPORTED_AT_FIELD_NUMBER: _ClassVar[int]
    PROVIDERS_FIELD_NUMBER: _ClassVar[int]
    MAX_DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_FIELD_NUMBER: _ClassVar[int]
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    STREAM_POLICY_FIELD_NUMBER: _ClassVar[int]
    STREAM_QUEUE_SIZE_FIELD_NUMBER: _ClassVar[int]
    REQUEST_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    VIEW_FIELD_NUMBER: _ClassVar[int]
    model: ModelInfo
    components_per_class: _containers.RepeatedScalarFieldContainer[int]
    image_height: int
    image_width: int
    image_fov: str
    sensor: str
    exported_at: str
    providers: _containers.RepeatedScalarFieldContainer[str]
    max_detections: int
    max_points: int
    max_message_bytes: int
    stream_policy: str
    stream_queue_size: int
    request_timeout_s: float
    view: str
    def __init__(self, model: _Optional[_Union[ModelInfo, _Mapping]] = ..., components_per_class: _Optional[_Iterable[int]] = ..., image_height: _Optional[int] = ..., image_width: _Optional[int] = ..., image_fov: _Optional[str] = ..., sensor: _Optional[str] = ..., exported_at: _Optional[str] = ..., providers: _Optional[_Iterable[str]] = ..., max_detections: _Optional[int] = ..., max_points: _Optional[int] = ..., max_message_bytes: _Optional[int] = ..., stream_policy: _Optional[str] = ..., stream_queue_size: _Optional[int] = ..., request_timeout_s: _Optional[float] = ..., view: _Optional[str] = ...) -> None: ...
