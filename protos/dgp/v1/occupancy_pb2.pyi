from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable
from typing import ClassVar as _ClassVar, Optional as _Optional

DESCRIPTOR: _descriptor.FileDescriptor

class OccupancyGrid(_message.Message):
    __slots__ = ("x_min_m", "x_max_m", "y_min_m", "y_max_m", "resolution_m", "times_s", "probs_u8", "origin_x_m", "origin_y_m", "origin_yaw_rad", "model_version")
    X_MIN_M_FIELD_NUMBER: _ClassVar[int]
    X_MAX_M_FIELD_NUMBER: _ClassVar[int]
    Y_MIN_M_FIELD_NUMBER: _ClassVar[int]
    Y_MAX_M_FIELD_NUMBER: _ClassVar[int]
    RESOLUTION_M_FIELD_NUMBER: _ClassVar[int]
    TIMES_S_FIELD_NUMBER: _ClassVar[int]
    PROBS_U8_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_X_M_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_Y_M_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_YAW_RAD_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    resolution_m: float
    times_s: _containers.RepeatedScalarFieldContainer[float]
    probs_u8: bytes
    origin_x_m: float
    origin_y_m: float
    origin_yaw_rad: float
    model_version: str
    def __init__(self, x_min_m: _Optional[float] = ..., x_max_m: _Optional[float] = ..., y_min_m: _Optional[float] = ..., y_max_m: _Optional[float] = ..., resolution_m: _Optional[float] = ..., times_s: _Optional[_Iterable[float]] = ..., probs_u8: _Optional[bytes] = ..., origin_x_m: _Optional[float] = ..., origin_y_m: _Optional[float] = ..., origin_yaw_rad: _Optional[float] = ..., model_version: _Optional[str] = ...) -> None: ...
