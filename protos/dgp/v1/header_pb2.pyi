from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class StageTiming(_message.Message):
    __slots__ = ("stage", "start_unix_s", "duration_ms")
    STAGE_FIELD_NUMBER: _ClassVar[int]
    START_UNIX_S_FIELD_NUMBER: _ClassVar[int]
    DURATION_MS_FIELD_NUMBER: _ClassVar[int]
    stage: str
    start_unix_s: float
    duration_ms: float
    def __init__(self, stage: _Optional[str] = ..., start_unix_s: _Optional[float] = ..., duration_ms: _Optional[float] = ...) -> None: ...

class Header(_message.Message):
    __slots__ = ("schema_version", "vehicle_id", "episode_id", "sequence", "sim_time_s", "send_time_unix_s", "timings")
    SCHEMA_VERSION_FIELD_NUMBER: _ClassVar[int]
    VEHICLE_ID_FIELD_NUMBER: _ClassVar[int]
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    SIM_TIME_S_FIELD_NUMBER: _ClassVar[int]
    SEND_TIME_UNIX_S_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    schema_version: int
    vehicle_id: str
    episode_id: str
    sequence: int
    sim_time_s: float
    send_time_unix_s: float
    timings: _containers.RepeatedCompositeFieldContainer[StageTiming]
    def __init__(self, schema_version: _Optional[int] = ..., vehicle_id: _Optional[str] = ..., episode_id: _Optional[str] = ..., sequence: _Optional[int] = ..., sim_time_s: _Optional[float] = ..., send_time_unix_s: _Optional[float] = ..., timings: _Optional[_Iterable[_Union[StageTiming, _Mapping]]] = ...) -> None: ...
