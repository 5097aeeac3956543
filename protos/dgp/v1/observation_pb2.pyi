from protos.dgp.v1 import header_pb2 as _header_pb2
from protos.dgp.v1 import sensors_pb2 as _sensors_pb2
from protos.dgp.v1 import state_pb2 as _state_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Observation(_message.Message):
    __slots__ = ("header", "camera", "route", "ego", "history", "target_speed_mps", "last_control")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    ROUTE_FIELD_NUMBER: _ClassVar[int]
    EGO_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    TARGET_SPEED_MPS_FIELD_NUMBER: _ClassVar[int]
    LAST_CONTROL_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    camera: _sensors_pb2.CameraFrame
    route: _state_pb2.Route
    ego: _state_pb2.EgoState
    history: _containers.RepeatedCompositeFieldContainer[_state_pb2.EgoState]
    target_speed_mps: float
    last_control: AppliedControl
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., camera: _Optional[_Union[_sensors_pb2.CameraFrame, _Mapping]] = ..., route: _Optional[_Union[_state_pb2.Route, _Mapping]] = ..., ego: _Optional[_Union[_state_pb2.EgoState, _Mapping]] = ..., history: _Optional[_Iterable[_Union[_state_pb2.EgoState, _Mapping]]] = ..., target_speed_mps: _Optional[float] = ..., last_control: _Optional[_Union[AppliedControl, _Mapping]] = ...) -> None: ...

class AppliedControl(_message.Message):
    __slots__ = ("throttle", "brake", "steer")
    THROTTLE_FIELD_NUMBER: _ClassVar[int]
    BRAKE_FIELD_NUMBER: _ClassVar[int]
    STEER_FIELD_NUMBER: _ClassVar[int]
    throttle: float
    brake: float
    steer: float
    def __init__(self, throttle: _Optional[float] = ..., brake: _Optional[float] = ..., steer: _Optional[float] = ...) -> None: ...
