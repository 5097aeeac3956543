from protos.dgp.v1 import header_pb2 as _header_pb2
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Error(_message.Message):
    __slots__ = ("header", "service", "code", "message", "key_expr")
    class Code(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        CODE_UNSPECIFIED: _ClassVar[Error.Code]
        CODE_MALFORMED: _ClassVar[Error.Code]
        CODE_INVALID_ARGUMENT: _ClassVar[Error.Code]
        CODE_INTERNAL: _ClassVar[Error.Code]
        CODE_OVERLOADED: _ClassVar[Error.Code]
    CODE_UNSPECIFIED: Error.Code
    CODE_MALFORMED: Error.Code
    CODE_INVALID_ARGUMENT: Error.Code
    CODE_INTERNAL: Error.Code
    CODE_OVERLOADED: Error.Code
    HEADER_FIELD_NUMBER: _ClassVar[int]
    SERVICE_FIELD_NUMBER: _ClassVar[int]
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    KEY_EXPR_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    service: str
    code: Error.Code
    message: str
    key_expr: str
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., service: _Optional[str] = ..., code: _Optional[_Union[Error.Code, str]] = ..., message: _Optional[str] = ..., key_expr: _Optional[str] = ...) -> None: ...
