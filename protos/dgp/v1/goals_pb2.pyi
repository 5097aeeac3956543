from protos.dgp.v1 import header_pb2 as _header_pb2
from protos.dgp.v1 import occupancy_pb2 as _occupancy_pb2
from protos.dgp.v1 import state_pb2 as _state_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Goal(_message.Message):
    __slots__ = ("s_m", "d_m", "speed_mps", "dyaw_rad", "x_m", "y_m", "yaw_rad", "log_prob")
    S_M_FIELD_NUMBER: _ClassVar[int]
    D_M_FIELD_NUMBER: _ClassVar[int]
    SPEED_MPS_FIELD_NUMBER: _ClassVar[int]
    DYAW_RAD_FIELD_NUMBER: _ClassVar[int]
    X_M_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    YAW_RAD_FIELD_NUMBER: _ClassVar[int]
    LOG_PROB_FIELD_NUMBER: _ClassVar[int]
    s_m: float
    d_m: float
    speed_mps: float
    dyaw_rad: float
    x_m: float
    y_m: float
    yaw_rad: float
    log_prob: float
    def __init__(self, s_m: _Optional[float] = ..., d_m: _Optional[float] = ..., speed_mps: _Optional[float] = ..., dyaw_rad: _Optional[float] = ..., x_m: _Optional[float] = ..., y_m: _Optional[float] = ..., yaw_rad: _Optional[float] = ..., log_prob: _Optional[float] = ...) -> None: ...

class GoalSet(_message.Message):
    __slots__ = ("header", "goals", "route", "ego", "model_version", "horizon_s", "occupancy")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    GOALS_FIELD_NUMBER: _ClassVar[int]
    ROUTE_FIELD_NUMBER: _ClassVar[int]
    EGO_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    HORIZON_S_FIELD_NUMBER: _ClassVar[int]
    OCCUPANCY_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    goals: _containers.RepeatedCompositeFieldContainer[Goal]
    route: _state_pb2.Route
    ego: _state_pb2.EgoState
    model_version: str
    horizon_s: float
    occupancy: _occupancy_pb2.OccupancyGrid
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., goals: _Optional[_Iterable[_Union[Goal, _Mapping]]] = ..., route: _Optional[_Union[_state_pb2.Route, _Mapping]] = ..., ego: _Optional[_Union[_state_pb2.EgoState, _Mapping]] = ..., model_version: _Optional[str] = ..., horizon_s: _Optional[float] = ..., occupancy: _Optional[_Union[_occupancy_pb2.OccupancyGrid, _Mapping]] = ...) -> None: ...
