from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable
from typing import ClassVar as _ClassVar, Optional as _Optional

DESCRIPTOR: _descriptor.FileDescriptor

class EgoState(_message.Message):
    __slots__ = ("x_m", "y_m", "speed_mps", "yaw_rad", "time_s")
    X_M_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    SPEED_MPS_FIELD_NUMBER: _ClassVar[int]
    YAW_RAD_FIELD_NUMBER: _ClassVar[int]
    TIME_S_FIELD_NUMBER: _ClassVar[int]
    x_m: float
    y_m: float
    speed_mps: float
    yaw_rad: float
    time_s: float
    def __init__(self, x_m: _Optional[float] = ..., y_m: _Optional[float] = ..., speed_mps: _Optional[float] = ..., yaw_rad: _Optional[float] = ..., time_s: _Optional[float] = ...) -> None: ...

class Route(_message.Message):
    __slots__ = ("x_m", "y_m", "road_half_width_m")
    X_M_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    ROAD_HALF_WIDTH_M_FIELD_NUMBER: _ClassVar[int]
    x_m: _containers.RepeatedScalarFieldContainer[float]
    y_m: _containers.RepeatedScalarFieldContainer[float]
    road_half_width_m: float
    def __init__(self, x_m: _Optional[_Iterable[float]] = ..., y_m: _Optional[_Iterable[float]] = ..., road_half_width_m: _Optional[float] = ...) -> None: ...
