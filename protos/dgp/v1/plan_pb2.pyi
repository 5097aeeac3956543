from protos.dgp.v1 import header_pb2 as _header_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Trajectory(_message.Message):
    __slots__ = ("x_m", "y_m", "speed_mps", "yaw_rad", "accel_mps2", "steer_rad", "cost", "goal_log_prob", "max_route_offset_m", "admissible", "score")
    X_M_FIELD_NUMBER: _ClassVar[int]
    Y_M_FIELD_NUMBER: _ClassVar[int]
    SPEED_MPS_FIELD_NUMBER: _ClassVar[int]
    YAW_RAD_FIELD_NUMBER: _ClassVar[int]
    ACCEL_MPS2_FIELD_NUMBER: _ClassVar[int]
    STEER_RAD_FIELD_NUMBER: _ClassVar[int]
    COST_FIELD_NUMBER: _ClassVar[int]
    GOAL_LOG_PROB_FIELD_NUMBER: _ClassVar[int]
    MAX_ROUTE_OFFSET_M_FIELD_NUMBER: _ClassVar[int]
    ADMISSIBLE_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    x_m: _containers.RepeatedScalarFieldContainer[float]
    y_m: _containers.RepeatedScalarFieldContainer[float]
    speed_mps: _containers.RepeatedScalarFieldContainer[float]
    yaw_rad: _containers.RepeatedScalarFieldContainer[float]
    accel_mps2: _containers.RepeatedScalarFieldContainer[float]
    steer_rad: _containers.RepeatedScalarFieldContainer[float]
    cost: float
    goal_log_prob: float
    max_route_offset_m: float
    admissible: bool
    score: float
    def __init__(self, x_m: _Optional[_Iterable[float]] = ..., y_m: _Optional[_Iterable[float]] = ..., speed_mps: _Optional[_Iterable[float]] = ..., yaw_rad: _Optional[_Iterable[float]] = ..., accel_mps2: _Optional[_Iterable[float]] = ..., steer_rad: _Optional[_Iterable[float]] = ..., cost: _Optional[float] = ..., goal_log_prob: _Optional[float] = ..., max_route_offset_m: _Optional[float] = ..., admissible: _Optional[bool] = ..., score: _Optional[float] = ...) -> None: ...

class SolverStatus(_message.Message):
    __slots__ = ("iterations", "converged", "solve_time_ms")
    ITERATIONS_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    SOLVE_TIME_MS_FIELD_NUMBER: _ClassVar[int]
    iterations: int
    converged: bool
    solve_time_ms: float
    def __init__(self, iterations: _Optional[int] = ..., converged: _Optional[bool] = ..., solve_time_ms: _Optional[float] = ...) -> None: ...

class Plan(_message.Message):
    __slots__ = ("header", "candidates", "chosen_index", "status", "dt_s")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    CHOSEN_INDEX_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    DT_S_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    candidates: _containers.RepeatedCompositeFieldContainer[Trajectory]
    chosen_index: int
    status: SolverStatus
    dt_s: float
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., candidates: _Optional[_Iterable[_Union[Trajectory, _Mapping]]] = ..., chosen_index: _Optional[int] = ..., status: _Optional[_Union[SolverStatus, _Mapping]] = ..., dt_s: _Optional[float] = ...) -> None: ...
