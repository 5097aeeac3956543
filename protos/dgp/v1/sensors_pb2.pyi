from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Image(_message.Message):
    __slots__ = ("width_px", "height_px", "encoding", "step_bytes", "data")
    class Encoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        ENCODING_UNSPECIFIED: _ClassVar[Image.Encoding]
        ENCODING_RGB8: _ClassVar[Image.Encoding]
        ENCODING_PNG: _ClassVar[Image.Encoding]
        ENCODING_JPEG: _ClassVar[Image.Encoding]
    ENCODING_UNSPECIFIED: Image.Encoding
    ENCODING_RGB8: Image.Encoding
    ENCODING_PNG: Image.Encoding
    ENCODING_JPEG: Image.Encoding
    WIDTH_PX_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_PX_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    STEP_BYTES_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    width_px: int
    height_px: int
    encoding: Image.Encoding
    step_bytes: int
    data: bytes
    def __init__(self, width_px: _Optional[int] = ..., height_px: _Optional[int] = ..., encoding: _Optional[_Union[Image.Encoding, str]] = ..., step_bytes: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class CameraInfo(_message.Message):
    __slots__ = ("width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px", "mount_x_m", "mount_y_m", "mount_z_m", "mount_yaw_rad", "mount_pitch_rad", "mount_roll_rad")
    WIDTH_PX_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_PX_FIELD_NUMBER: _ClassVar[int]
    FX_PX_FIELD_NUMBER: _ClassVar[int]
    FY_PX_FIELD_NUMBER: _ClassVar[int]
    CX_PX_FIELD_NUMBER: _ClassVar[int]
    CY_PX_FIELD_NUMBER: _ClassVar[int]
    MOUNT_X_M_FIELD_NUMBER: _ClassVar[int]
    MOUNT_Y_M_FIELD_NUMBER: _ClassVar[int]
    MOUNT_Z_M_FIELD_NUMBER: _ClassVar[int]
    MOUNT_YAW_RAD_FIELD_NUMBER: _ClassVar[int]
    MOUNT_PITCH_RAD_FIELD_NUMBER: _ClassVar[int]
    MOUNT_ROLL_RAD_FIELD_NUMBER: _ClassVar[int]
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    mount_x_m: float
    mount_y_m: float
    mount_z_m: float
    mount_yaw_rad: float
    mount_pitch_rad: float
    mount_roll_rad: float
    def __init__(self, width_px: _Optional[int] = ..., height_px: _Optional[int] = ..., fx_px: _Optional[float] = ..., fy_px: _Optional[float] = ..., cx_px: _Optional[float] = ..., cy_px: _Optional[float] = ..., mount_x_m: _Optional[float] = ..., mount_y_m: _Optional[float] = ..., mount_z_m: _Optional[float] = ..., mount_yaw_rad: _Optional[float] = ..., mount_pitch_rad: _Optional[float] = ..., mount_roll_rad: _Optional[float] = ...) -> None: ...

class CameraFrame(_message.Message):
    __slots__ = ("image", "info")
    IMAGE_FIELD_NUMBER: _ClassVar[int]
    INFO_FIELD_NUMBER: _ClassVar[int]
    image: Image
    info: CameraInfo
    def __init__(self, image: _Optional[_Union[Image, _Mapping]] = ..., info: _Optional[_Union[CameraInfo, _Mapping]] = ...) -> None: ...
