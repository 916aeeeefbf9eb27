from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Array(_message.Message):
    __slots__ = ("data", "dtype", "shape")
    DATA_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, data: _Optional[bytes] = ..., dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class Header(_message.Message):
    __slots__ = ("stream_id", "seq", "stamp")
    STREAM_ID_FIELD_NUMBER: _ClassVar[int]
    SEQ_FIELD_NUMBER: _ClassVar[int]
    STAMP_FIELD_NUMBER: _ClassVar[int]
    stream_id: str
    seq: int
    stamp: float
    def __init__(self, stream_id: _Optional[str] = ..., seq: _Optional[int] = ..., stamp: _Optional[float] = ...) -> None: ...

class CameraFrame(_message.Message):
    __slots__ = ("header", "frame_index", "images", "depth")
    class ImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Array
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    header: Header
    frame_index: int
    images: _containers.MessageMap[str, Array]
    depth: Array
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., frame_index: _Optional[int] = ..., images: _Optional[_Mapping[str, Array]] = ..., depth: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class ImuBatch(_message.Message):
    __slots__ = ("header", "t", "gyro", "accel")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    GYRO_FIELD_NUMBER: _ClassVar[int]
    ACCEL_FIELD_NUMBER: _ClassVar[int]
    header: Header
    t: Array
    gyro: Array
    accel: Array
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., t: _Optional[_Union[Array, _Mapping]] = ..., gyro: _Optional[_Union[Array, _Mapping]] = ..., accel: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class TrackedFeatures(_message.Message):
    __slots__ = ("header", "frame_index", "t", "is_keyframe", "track_ids", "uv_left", "uv_right")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    T_FIELD_NUMBER: _ClassVar[int]
    IS_KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    TRACK_IDS_FIELD_NUMBER: _ClassVar[int]
    UV_LEFT_FIELD_NUMBER: _ClassVar[int]
    UV_RIGHT_FIELD_NUMBER: _ClassVar[int]
    header: Header
    frame_index: int
    t: float
    is_keyframe: bool
    track_ids: Array
    uv_left: Array
    uv_right: Array
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., frame_index: _Optional[int] = ..., t: _Optional[float] = ..., is_keyframe: _Optional[bool] = ..., track_ids: _Optional[_Union[Array, _Mapping]] = ..., uv_left: _Optional[_Union[Array, _Mapping]] = ..., uv_right: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...

class DenseFactorPacket(_message.Message):
    __slots__ = ("header", "iteration", "ii", "jj", "target", "weight", "feature_weight", "appearance", "imu_weight", "new_keyframe", "new_keyframe_t", "new_keyframe_depth", "pose_times", "observed_depth", "global_phase", "jj_camera", "new_keyframe_flow", "more_parts")
    class AppearanceEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: int
        value: Array
        def __init__(self, key: _Optional[int] = ..., value: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ITERATION_FIELD_NUMBER: _ClassVar[int]
    II_FIELD_NUMBER: _ClassVar[int]
    JJ_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_FIELD_NUMBER: _ClassVar[int]
    FEATURE_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    APPEARANCE_FIELD_NUMBER: _ClassVar[int]
    IMU_WEIGHT_FIELD_NUMBER: _ClassVar[int]
    NEW_KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    NEW_KEYFRAME_T_FIELD_NUMBER: _ClassVar[int]
    NEW_KEYFRAME_DEPTH_FIELD_NUMBER: _ClassVar[int]
    POSE_TIMES_FIELD_NUMBER: _ClassVar[int]
    OBSERVED_DEPTH_FIELD_NUMBER: _ClassVar[int]
    GLOBAL_PHASE_FIELD_NUMBER: _ClassVar[int]
    JJ_CAMERA_FIELD_NUMBER: _ClassVar[int]
    NEW_KEYFRAME_FLOW_FIELD_NUMBER: _ClassVar[int]
    MORE_PARTS_FIELD_NUMBER: _ClassVar[int]
    header: Header
    iteration: int
    ii: Array
    jj: Array
    target: Array
    weight: Array
    feature_weight: Array
    appearance: _containers.MessageMap[int, Array]
    imu_weight: Array
    new_keyframe: int
    new_keyframe_t: float
    new_keyframe_depth: Array
    pose_times: Array
    observed_depth: Array
    global_phase: bool
    jj_camera: Array
    new_keyframe_flow: float
    more_parts: bool
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., iteration: _Optional[int] = ..., ii: _Optional[_Union[Array, _Mapping]] = ..., jj: _Optional[_Union[Array, _Mapping]] = ..., target: _Optional[_Union[Array, _Mapping]] = ..., weight: _Optional[_Union[Array, _Mapping]] = ..., feature_weight: _Optional[_Union[Array, _Mapping]] = ..., appearance: _Optional[_Mapping[int, Array]] = ..., imu_weight: _Optional[_Union[Array, _Mapping]] = ..., new_keyframe: _Optional[int] = ..., new_keyframe_t: _Optional[float] = ..., new_keyframe_depth: _Optional[_Union[Array, _Mapping]] = ..., pose_times: _Optional[_Union[Array, _Mapping]] = ..., observed_depth: _Optional[_Union[Array, _Mapping]] = ..., global_phase: _Optional[bool] = ..., jj_camera: _Optional[_Union[Array, _Mapping]] = ..., new_keyframe_flow: _Optional[float] = ..., more_parts: _Optional[bool] = ...) -> None: ...

class State(_message.Message):
    __slots__ = ("header", "frame_indices", "times", "T_wb", "velocities", "gyro_bias", "accel_bias", "depths")
    class DepthsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: int
        value: Array
        def __init__(self, key: _Optional[int] = ..., value: _Optional[_Union[Array, _Mapping]] = ...) -> None: ...
    HEADER_FIELD_NUMBER: _ClassVar[int]
    FRAME_INDICES_FIELD_NUMBER: _ClassVar[int]
    TIMES_FIELD_NUMBER: _ClassVar[int]
    T_WB_FIELD_NUMBER: _ClassVar[int]
    VELOCITIES_FIELD_NUMBER: _ClassVar[int]
    GYRO_BIAS_FIELD_NUMBER: _ClassVar[int]
    ACCEL_BIAS_FIELD_NUMBER: _ClassVar[int]
    DEPTHS_FIELD_NUMBER: _ClassVar[int]
    header: Header
    frame_indices: Array
    times: Array
    T_wb: Array
    velocities: Array
    gyro_bias: Array
    accel_bias: Array
    depths: _containers.MessageMap[int, Array]
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., frame_indices: _Optional[_Union[Array, _Mapping]] = ..., times: _Optional[_Union[Array, _Mapping]] = ..., T_wb: _Optional[_Union[Array, _Mapping]] = ..., velocities: _Optional[_Union[Array, _Mapping]] = ..., gyro_bias: _Optional[_Union[Array, _Mapping]] = ..., accel_bias: _Optional[_Union[Array, _Mapping]] = ..., depths: _Optional[_Mapping[int, Array]] = ...) -> None: ...

class Status(_message.Message):
    __slots__ = ("header", "process", "state", "message")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    PROCESS_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    header: Header
    process: str
    state: str
    message: str
    def __init__(self, header: _Optional[_Union[Header, _Mapping]] = ..., process: _Optional[str] = ..., state: _Optional[str] = ..., message: _Optional[str] = ...) -> None: ...
