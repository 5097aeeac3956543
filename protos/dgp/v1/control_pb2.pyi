from protos.dgp.v1 import header_pb2 as _header_pb2
from protos.dgp.v1 import plan_pb2 as _plan_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Control(_message.Message):
    __slots__ = ("header", "throttle", "brake", "steer", "accel_mps2", "steer_rad", "fail_safe")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    THROTTLE_FIELD_NUMBER: _ClassVar[int]
    BRAKE_FIELD_NUMBER: _ClassVar[int]
    STEER_FIELD_NUMBER: _ClassVar[int]
    ACCEL_MPS2_FIELD_NUMBER: _ClassVar[int]
    STEER_RAD_FIELD_NUMBER: _ClassVar[int]
    FAIL_SAFE_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    throttle: float
    brake: float
    steer: float
    accel_mps2: float
    steer_rad: float
    fail_safe: bool
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., throttle: _Optional[float] = ..., brake: _Optional[float] = ..., steer: _Optional[float] = ..., accel_mps2: _Optional[float] = ..., steer_rad: _Optional[float] = ..., fail_safe: _Optional[bool] = ...) -> None: ...

class PlannerOutput(_message.Message):
    __slots__ = ("control", "plan")
    CONTROL_FIELD_NUMBER: _ClassVar[int]
    PLAN_FIELD_NUMBER: _ClassVar[int]
    control: Control
    plan: _plan_pb2.Plan
    def __init__(self, control: _Optional[_Union[Control, _Mapping]] = ..., plan: _Optional[_Union[_plan_pb2.Plan, _Mapping]] = ...) -> None: ...
