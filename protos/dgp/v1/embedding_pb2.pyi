from protos.dgp.v1 import header_pb2 as _header_pb2
from protos.dgp.v1 import occupancy_pb2 as _occupancy_pb2
from protos.dgp.v1 import state_pb2 as _state_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SceneEmbedding(_message.Message):
    __slots__ = ("header", "values", "dim", "model_version", "route", "ego", "history", "occupancy", "target_speed_mps")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    ROUTE_FIELD_NUMBER: _ClassVar[int]
    EGO_FIELD_NUMBER: _ClassVar[int]
    HISTORY_FIELD_NUMBER: _ClassVar[int]
    OCCUPANCY_FIELD_NUMBER: _ClassVar[int]
    TARGET_SPEED_MPS_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    values: _containers.RepeatedScalarFieldContainer[float]
    dim: int
    model_version: str
    route: _state_pb2.Route
    ego: _state_pb2.EgoState
    history: _containers.RepeatedCompositeFieldContainer[_state_pb2.EgoState]
    occupancy: _occupancy_pb2.OccupancyGrid
    target_speed_mps: float
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., values: _Optional[_Iterable[float]] = ..., dim: _Optional[int] = ..., model_version: _Optional[str] = ..., route: _Optional[_Union[_state_pb2.Route, _Mapping]] = ..., ego: _Optional[_Union[_state_pb2.EgoState, _Mapping]] = ..., history: _Optional[_Iterable[_Union[_state_pb2.EgoState, _Mapping]]] = ..., occupancy: _Optional[_Union[_occupancy_pb2.OccupancyGrid, _Mapping]] = ..., target_speed_mps: _Optional[float] = ...) -> None: ...
