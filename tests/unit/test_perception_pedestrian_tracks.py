"""Pedestrian tracks: a lost pedestrian is coasted at constant velocity (world frame, under a
moving and turning ego) for the coast time and no longer; single detections never coast; a
re-detected pedestrian continues its track; resets and bounds; and the perception service paints
what the detector lost."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.perception.pedestrian_tracks import PedestrianTracks, TrackSettings, VehicleTracks

DT_S = 0.05


def _ego_pose(t: float) -> tuple[float, float, float]:
    """An ego driving a left curve at 5 m/s: the vehicle frame moves and turns every step."""
    yaw = 0.2 * t
    return (10.0 + 5.0 * t * math.cos(yaw), -3.0 + 5.0 * t * math.sin(yaw), yaw)


def _to_vehicle(world_xy: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    x0, y0, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    rel = np.asarray(world_xy, dtype=float).reshape(-1, 2) - (x0, y0)
    return np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]])


def _walker(t: float) -> np.ndarray:
    """A pedestrian crossing at 1.2 m/s in the world frame."""
    return np.array([22.0 + 0.3 * t, 4.0 - 1.2 * t])


def test_a_lost_pedestrian_is_coasted_at_its_velocity_then_dropped() -> None:
    tracks = PedestrianTracks(TrackSettings(coast_s=1.0))
    for k in range(20):  # one second of detections, the last at 0.95 s
        t = k * DT_S
        assert len(tracks.update(t, _ego_pose(t), _to_vehicle(_walker(t), _ego_pose(t)))) == 0
    for k in range(20, 39):  # lost: coasted for the next 0.9 s
        t = k * DT_S
        coasted = tracks.update(t, _ego_pose(t), np.zeros((0, 2)))
        assert len(coasted) == 1
        np.testing.assert_allclose(coasted.xy_m[0], _to_vehicle(_walker(t), _ego_pose(t))[0], atol=1e-6)
        assert coasted.coasted_s[0] == pytest.approx(t - 0.95)
    assert len(tracks.update(2.0, _ego_pose(2.0), np.zeros((0, 2)))) == 0 and len(tracks) == 0


def test_unconfirmed_detections_never_coast() -> None:
    tracks = PedestrianTracks(TrackSettings(min_hits=4))
    for k in range(3):  # three detections: not yet a track
        tracks.update(k * DT_S, (0.0, 0.0, 0.0), np.array([[10.0, 1.0]]))
    assert len(tracks.update(3 * DT_S, (0.0, 0.0, 0.0), np.zeros((0, 2)))) == 0
    assert len(tracks.update(0.5, (0.0, 0.0, 0.0), np.zeros((0, 2)))) == 0
    assert len(tracks) == 0  # dropped after unconfirmed_drop_s


def test_a_redetected_pedestrian_continues_its_track() -> None:
    tracks = PedestrianTracks()
    pose = (0.0, 0.0, 0.0)
    for k in range(10):
        tracks.update(k * DT_S, pose, np.array([[10.0, 1.0]]))
    assert len(tracks.update(10 * DT_S, pose, np.zeros((0, 2)))) == 1
    assert len(tracks.update(11 * DT_S, pose, np.array([[10.1, 1.0]]))) == 0  # matched: not added
    assert len(tracks) == 1
    coasted = tracks.update(12 * DT_S, pose, np.zeros((0, 2)))
    assert len(coasted) == 1 and coasted.coasted_s[0] == pytest.approx(DT_S)


def test_two_pedestrians_keep_their_own_tracks() -> None:
    tracks = PedestrianTracks()
    pose = (0.0, 0.0, 0.0)
    for k in range(12):
        t = k * DT_S
        tracks.update(t, pose, np.array([[10.0, 3.0 - t], [12.0, -3.0 + t]]))
    coasted = tracks.update(12 * DT_S, pose, np.array([[12.0, -3.0 + 12 * DT_S]]))
    assert len(coasted) == 1
    np.testing.assert_allclose(coasted.xy_m[0], [10.0, 3.0 - 12 * DT_S], atol=1e-6)


def test_only_a_pedestrian_lost_near_the_ego_coasts() -> None:
    pose = (0.0, 0.0, 0.0)
    for x_m, coasts in ((11.0, True), (13.0, False)):
        tracks = PedestrianTracks(TrackSettings(coast_range_m=12.0))
        for k in range(10):
            tracks.update(k * DT_S, pose, np.array([[x_m, 3.0]]))  # range 11.4 / 13.3 m
        assert len(tracks.update(10 * DT_S, pose, np.zeros((0, 2)))) == int(coasts)


def test_a_coasted_track_where_the_detector_sees_a_pedestrian_is_a_duplicate() -> None:
    pose = (0.0, 0.0, 0.0)
    for duplicate_m, coasted in ((2.0, 0), (1.0, 1)):
        tracks = PedestrianTracks(TrackSettings(gate_m=1.0, duplicate_m=duplicate_m))
        for k in range(10):
            tracks.update(k * DT_S, pose, np.array([[9.0, 1.0]]))
        # the placement jumps 1.5 m (past the gate): a new track takes it; the old one is a copy
        assert len(tracks.update(10 * DT_S, pose, np.array([[9.0, 2.5]]))) == coasted
        assert len(tracks) == 1 + coasted


def test_the_velocity_is_a_pedestrians_and_needs_a_span() -> None:
    pose = (0.0, 0.0, 0.0)
    fast = PedestrianTracks(TrackSettings(max_speed_mps=3.0, gate_m=5.0))
    for k in range(20):
        fast.update(k * DT_S, pose, np.array([[10.0, 5.0 * k * DT_S]]))  # 5 m/s: no pedestrian
    got = fast.update(20 * DT_S + 0.5, pose, np.zeros((0, 2)))
    assert got.xy_m[0, 1] == pytest.approx(19 * DT_S * 5.0 + 3.0 * (0.5 + DT_S))
    short = PedestrianTracks(TrackSettings(min_velocity_span_s=0.4))
    for k in range(5):  # 0.2 s of detections moving 1 m/s
        short.update(k * DT_S, pose, np.array([[10.0, k * DT_S]]))
    got = short.update(1.0, pose, np.zeros((0, 2)))
    np.testing.assert_allclose(got.xy_m[0], [10.0, 4 * DT_S])  # too short a span: it stands


@pytest.mark.parametrize("next_time_s", [0.4, 5.0])  # back in time; a gap past max_gap_s
def test_time_going_back_or_a_gap_restarts(next_time_s: float) -> None:
    tracks = PedestrianTracks()
    for k in range(10):
        tracks.update(1.0 + k * DT_S, (0.0, 0.0, 0.0), np.array([[10.0, 1.0]]))
    assert len(tracks.update(next_time_s, (0.0, 0.0, 0.0), np.zeros((0, 2)))) == 0
    assert len(tracks) == 0


def test_vehicles_have_their_own_tracks_a_new_episode_none_and_the_number_is_bounded() -> None:
    tracks = VehicleTracks(max_vehicles=3)
    pose = (0.0, 0.0, 0.0)
    for k in range(10):
        tracks.update("a", "ep1", k * DT_S, pose, np.array([[10.0, 1.0]]))
    assert len(tracks.update("b", "ep1", 10 * DT_S, pose, np.zeros((0, 2)))) == 0
    assert len(tracks.update("a", "ep1", 10 * DT_S, pose, np.zeros((0, 2)))) == 1
    assert len(tracks.update("a", "ep2", 11 * DT_S, pose, np.zeros((0, 2)))) == 0
    for name in ("c", "d", "e"):
        tracks.update(name, "ep", 0.0, pose, np.zeros((0, 2)))
    assert len(tracks) == 3


def test_bad_settings_and_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="coast_s"):
        TrackSettings(coast_s=-1.0)
    with pytest.raises(ValueError, match="min_hits"):
        TrackSettings(min_hits=1)
    with pytest.raises(ValueError, match="finite"):
        PedestrianTracks().update(math.nan, (0.0, 0.0, 0.0), np.zeros((0, 2)))


def test_the_perceiver_paints_the_pedestrian_the_detector_lost() -> None:
    from clients.sim.scene import CameraInfo
    from services.core.types import EgoState
    from services.perception.service import Perceiver
    from tests.unit.test_perception_pedestrians import (
        TINY_CAMERA_KW,
        _FixedDetector,
        _observation,
        _tiny_runtime,
    )

    camera = CameraInfo.from_fov(**TINY_CAMERA_KW)
    runtime = _tiny_runtime()
    detector = _FixedDetector((9.0, 0.5), camera)  # in the ego's lane
    runtime.attach_pedestrians(detector)
    cell = (int(9.0 / 0.5), int((0.5 + 20.0) / 0.5))

    def drive(perceiver: Perceiver, times_s) -> list[float]:
        return [
            float(
                perceiver.compute(_observation(EgoState(3.0, 1.0, 0.0, 0.4, t), camera)).occupancy.probs[0][
                    cell
                ]
            )
            for t in times_s
        ]

    for tracks in (None, VehicleTracks(TrackSettings(coast_s=1.0))):
        perceiver = Perceiver(runtime, "perception-test", tracks=tracks)
        detector.forward = _FixedDetector.forward.__get__(detector)
        assert min(drive(perceiver, [k * DT_S for k in range(10)])) >= 0.85
        detector.forward = lambda image: _FixedDetector.forward(detector, image) - 20.0  # lost
        lost = drive(perceiver, [0.5, 1.0, 1.4, 1.55])
        if tracks is None:
            assert lost == [0.0] * 4
        else:
            assert min(lost[:3]) >= 0.85 and lost[3] == 0.0  # coasted until 1 s after the last sight
