"""The camera's one home (:mod:`services.core.camera`): every default camera is the same twelve
numbers, bit for bit, the codec and the HTTP schema apply the same bounds, and the numpy mount
pose is the OFT's."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.core.camera import (
    CAMERA_FIELDS,
    DEFAULT_CAMERA,
    MAX_FOCAL_PX,
    CameraModel,
    camera_problem,
    mount_pose,
    pinhole_from_fov,
)


def test_every_default_camera_is_the_core_one_bit_for_bit() -> None:
    import torch

    from clients.sim.env import DEFAULT_CAMERA as SIM_ENV_CAMERA
    from clients.sim.scene import CameraInfo
    from services.gateway.schemas import DEFAULT_CAMERA as GATEWAY_CAMERA
    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionConfig

    expected = DEFAULT_CAMERA.as_dict()
    assert tuple(expected) == CAMERA_FIELDS
    assert dataclasses.asdict(CameraInfo()) == expected
    assert dataclasses.asdict(SIM_ENV_CAMERA) == expected
    assert dataclasses.asdict(GATEWAY_CAMERA) == expected
    assert dataclasses.asdict(CameraInfo.from_fov(256, 144, 90.0)) == expected
    torch.manual_seed(0)
    runtime = PerceptionRuntime(precision="fp32", compile=False)
    config = runtime.config
    assert (
        (config.image_width_px, config.image_height_px)
        == (256, 144)
        == (PerceptionConfig().image_width_px, 144)
    )
    warm = runtime.default_camera().table()[0].tolist()  # the warm-up camera
    assert warm == [float(expected[n]) for n in CAMERA_FIELDS]


def test_pinhole_from_fov_is_the_textbook_pinhole() -> None:
    k = pinhole_from_fov(320, 240, 60.0)
    assert k["fx_px"] == k["fy_px"] == pytest.approx(160.0 / math.tan(math.radians(30.0)))
    assert (k["cx_px"], k["cy_px"]) == (159.5, 119.5)
    # 90 degrees across 256 px: f = W / 2 (to the ulp: numpy's tan differs by one ulp between CPUs)
    assert DEFAULT_CAMERA.fx_px == pytest.approx(128.0, rel=1e-12)


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ({"fx_px": 0.0}, "fx_px: 0.0 must be in (0,"),
        ({"fy_px": MAX_FOCAL_PX * 2}, "fy_px"),
        ({"cx_px": 300.0}, "cx_px: 300.0 must be within the image"),
        ({"mount_y_m": 11.0}, "mount_y_m: 11.0 must be within +-10 m"),
        ({"mount_z_m": 0.0}, "must be > 0 (above the ground)"),
        ({"mount_roll_rad": 4.0}, "mount_roll_rad: 4.0 must be within [-pi, pi]"),
    ],
)
def test_camera_problem_names_the_broken_parameter(change: dict, words: str) -> None:
    assert camera_problem(DEFAULT_CAMERA.as_dict()) is None
    assert words in (camera_problem({**DEFAULT_CAMERA.as_dict(), **change}) or "")


def test_the_codec_decodes_into_the_core_camera_and_refuses_by_the_same_rule() -> None:
    from protos.dgp.v1 import sensors_pb2
    from services.runtime import codec
    from services.runtime.errors import DecodeError

    msg = codec.encode_camera_info(DEFAULT_CAMERA)
    back = codec.decode_camera_info(msg)
    assert isinstance(back, CameraModel) and back == DEFAULT_CAMERA
    bad = sensors_pb2.CameraInfo()
    bad.CopyFrom(msg)
    bad.mount_z_m = -1.0
    with pytest.raises(DecodeError, match="mount_z_m"):
        codec.decode_camera_info(bad)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mount_pose_is_a_rotation_and_equals_the_ofts_vehicle_to_optical(seed: int) -> None:
    import torch

    from services.perception.oft import CameraBatch, vehicle_to_optical

    rng = np.random.default_rng(seed)
    camera = dataclasses.replace(
        DEFAULT_CAMERA,
        mount_x_m=float(rng.uniform(0.5, 2.5)),
        mount_y_m=float(rng.uniform(-0.5, 0.5)),
        mount_z_m=float(rng.uniform(1.0, 2.0)),
        mount_yaw_rad=float(rng.uniform(-0.5, 0.5)),
        mount_pitch_rad=float(rng.uniform(-0.3, 0.3)),
        mount_roll_rad=float(rng.uniform(-0.2, 0.2)),
    )
    r_vo, t = mount_pose(camera)
    np.testing.assert_allclose(r_vo.T @ r_vo, np.eye(3), atol=1e-12)
    assert np.linalg.det(r_vo) == pytest.approx(1.0)
    points = rng.uniform(-20.0, 20.0, (64, 3))
    ref = vehicle_to_optical(torch.from_numpy(points)[None], CameraBatch.from_infos([camera.as_dict()]))
    np.testing.assert_allclose((points - t) @ r_vo, ref[0].numpy(), atol=1e-9)
    # the optical axis of a level, straight camera is the vehicle's x axis
    level, _ = mount_pose(DEFAULT_CAMERA)
    np.testing.assert_allclose(level @ np.array([0.0, 0.0, 1.0]), [1.0, 0.0, 0.0], atol=1e-15)
