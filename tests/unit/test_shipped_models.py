"""The checkpoints shipped in ``models/`` load with the current code and fit each other.

A format change that leaves a stale file behind, or a goal flow trained on another perception
model than the one shipped, fails here rather than at service start-up."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

MODELS = Path(__file__).resolve().parents[2] / "models"


def test_the_shipped_perception_checkpoint_loads_and_matches_its_metrics_and_card():
    from services.perception.model import PerceptionNet

    net = PerceptionNet.load(MODELS / "perception.safetensors")  # verifies the content hash
    metrics = json.loads((MODELS / "perception.metrics.json").read_text())
    assert net.model_version == metrics["model_version"]
    assert net.model_version in (MODELS / "README.md").read_text()
    # the model card's claim: held-out next speed and steering below the repeat baselines
    assert metrics["speed_mae_mps"] < metrics["speed_mae_repeat_mps"]
    assert metrics["steer_mae"] < metrics["steer_mae_repeat"]
    assert bool((net.context_std != 1.0).any())  # standardisation statistics were fitted


def test_the_shipped_goal_flow_was_trained_on_the_shipped_perception():
    from services.goal_flow.model import GoalFlow, read_checkpoint_info
    from services.perception.model import read_checkpoint_info as perception_info

    path = MODELS / "goal_flow.safetensors"
    flow = GoalFlow.load(path)
    info = read_checkpoint_info(path)
    assert (
        info.get("perception_model_version")
        == perception_info(MODELS / "perception.safetensors")["model_version"]
    )
    assert flow.model_version in (MODELS / "README.md").read_text()


@pytest.mark.parametrize("name", ["actuation.json", "actuation_default.json"])
def test_the_shipped_actuation_maps_load_and_round_trip(name: str):
    from services.core.actuation import ActuationMap

    amap = ActuationMap.from_file(MODELS / name)  # validates every field
    for accel_mps2, steer_rad in ((-2.0, 0.1), (0.5, -0.2), (1.5, 0.0)):
        control = amap.to_normalised(accel_mps2, steer_rad, 5.0)
        assert amap.to_physical(control, 5.0) == pytest.approx((accel_mps2, steer_rad), abs=1e-6)


def test_the_shipped_cil_head_was_trained_on_the_shipped_perception():
    from services.cil.model import CilHead, read_checkpoint_info
    from services.perception.model import read_checkpoint_info as perception_info

    path = MODELS / "cil.safetensors"
    head = CilHead.load(path)  # verifies the content hash
    info = read_checkpoint_info(path)
    metrics = json.loads((MODELS / "cil.metrics.json").read_text())
    perception = perception_info(MODELS / "perception.safetensors")["model_version"]
    assert info["perception_model_version"] == perception == metrics["perception_model_version"]
    assert head.model_version == metrics["model_version"]
    assert head.model_version in (MODELS / "README.md").read_text()
    assert head.config.embedding_dim == 256
    # the model card's claim: held-out steering well below repeating the previous command
    assert metrics["held_out"]["steer_mae"] < metrics["held_out"]["steer_mae_repeat"]


def test_the_shipped_occupancy_network_loads_in_the_default_perception_config(monkeypatch):
    """``DGP_PERCEPTION_OCCUPANCY`` unset: the perception service attaches the shipped network
    to the shipped perception model; its version is the metrics file's and the card's."""
    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionNet
    from services.perception.occupancy import OccupancyNet
    from services.perception.service import PerceptionSettings, load_occupancy
    from services.runtime.settings import load_settings

    monkeypatch.chdir(MODELS.parent.parent)  # the default path does not depend on the working directory
    monkeypatch.delenv("DGP_PERCEPTION_OCCUPANCY", raising=False)
    runtime = PerceptionRuntime(
        PerceptionNet.load(MODELS / "perception.safetensors"), precision="fp32", compile=False
    )
    load_occupancy(runtime, load_settings("perception", PerceptionSettings).occupancy)
    net = runtime.occupancy_net
    assert isinstance(net, OccupancyNet)
    metrics = json.loads((MODELS / "occupancy.metrics.json").read_text())
    assert net.model_version == metrics["model_version"]
    card = (MODELS / "README.md").read_text()
    assert net.model_version in card
    # the card quotes the held-out figures of the metrics file
    assert f"{metrics['iou'][0]:.3f}" in card and f"{metrics['recall'][0]:.3f}" in card


@pytest.mark.slow
def test_the_shipped_occupancy_network_finds_the_traffic_of_fresh_town01_episodes():
    """On two expert episodes with route seeds outside the training collection (seeds 0-119),
    the shipped network's t + 0 occupancy at p >= 0.5 overlaps the ground truth as the card
    says: IoU and recall within a margin of the held-out figures (few frames, so the margin is
    wide; a broken camera model, label frame or weight file scores near 0)."""
    import tempfile

    import torch

    from clients.harness.collect import collect_episode
    from clients.harness.dataset import FORMAT_VERSION, write_episode, write_manifest
    from services.perception.occupancy import OccupancyNet
    from training.occupancy import build_cache, evaluate

    net = OccupancyNet.load(MODELS / "occupancy.safetensors").eval()
    metrics = json.loads((MODELS / "occupancy.metrics.json").read_text())
    with tempfile.TemporaryDirectory() as root:
        episodes = []
        for seed in (900, 901):
            arrays, meta = collect_episode("town01", seed, max_steps=600)
            name = f"town01_{seed:05d}"
            write_episode(Path(root) / "episodes" / f"{name}.npz", arrays)
            episodes.append({"name": name, "route_seed": seed, **meta})
        write_manifest(Path(root), {"format_version": FORMAT_VERSION, "town": "town01", "episodes": episodes})
        plan = [(e["name"], t) for e in episodes for t in range(0, int(e["steps"]), 10)]
        cache = build_cache(root, plan, net.config.spec)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fresh = evaluate(net, cache, net.config.spec)
    finally:
        torch.set_num_threads(previous)
    assert fresh["occupied_fraction_t0"] > 0.001  # the episodes do have traffic in view
    assert fresh["iou"][0] >= 0.5 * metrics["iou"][0]
    assert fresh["recall"][0] >= 0.5 * metrics["recall"][0]


def test_the_shipped_pedestrian_detector_loads_in_the_default_perception_config(monkeypatch):
    """``DGP_PERCEPTION_PEDESTRIANS`` unset: the perception service attaches the shipped detector;
    its version, threshold and held-out figures are the metrics file's and the card's."""
    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionNet
    from services.perception.pedestrians import PedestrianNet
    from services.perception.service import PerceptionSettings, load_pedestrians
    from services.runtime.settings import load_settings

    monkeypatch.chdir(MODELS.parent.parent)
    monkeypatch.delenv("DGP_PERCEPTION_PEDESTRIANS", raising=False)
    runtime = PerceptionRuntime(
        PerceptionNet.load(MODELS / "perception.safetensors"), precision="fp32", compile=False
    )
    load_pedestrians(runtime, load_settings("perception", PerceptionSettings).pedestrians)
    net = runtime.pedestrian_net
    assert isinstance(net, PedestrianNet)
    _assert_detector_is_the_cards(net, "pedestrians")


@pytest.mark.slow
def test_the_shipped_pedestrian_detector_finds_the_pedestrians_of_fresh_episodes():
    """On two expert episodes of town01_busy with route seeds outside its collection (600-669),
    precision and recall of the placed detections at the checkpoint's threshold are within a
    margin of the held-out figures (a broken camera model, placement or weight file scores
    near 0)."""
    from services.perception.pedestrians import PedestrianNet

    net = PedestrianNet.load(MODELS / "pedestrians.safetensors").eval()
    metrics = json.loads((MODELS / "pedestrians.metrics.json").read_text())
    best = metrics["by_threshold"][f"{metrics['best_threshold']:.2f}"]
    got = _fresh_detector_figures(net, (900, 901), 600, "pedestrians")
    assert sum(got["pedestrians_by_range"]) >= 20  # the episodes do have pedestrians in view
    assert got["recall"] >= 0.6 * best["recall"] and got["precision"] >= 0.6 * best["precision"]


def test_the_shipped_vehicle_detector_loads_in_the_default_perception_config(monkeypatch):
    """``DGP_PERCEPTION_VEHICLES`` unset: the perception service attaches the shipped vehicle
    detector; its version, threshold and held-out figures are the metrics file's and the card's,
    and with the shipped pedestrian detector both run in one pass."""
    import torch

    from services.perception.inference import PerceptionRuntime
    from services.perception.model import PerceptionNet
    from services.perception.service import PerceptionSettings, load_pedestrians, load_vehicles
    from services.perception.vehicles import VehicleNet
    from services.runtime.settings import load_settings

    monkeypatch.chdir(MODELS.parent.parent)
    monkeypatch.delenv("DGP_PERCEPTION_VEHICLES", raising=False)
    monkeypatch.delenv("DGP_PERCEPTION_PEDESTRIANS", raising=False)
    runtime = PerceptionRuntime(
        PerceptionNet.load(MODELS / "perception.safetensors"), precision="fp32", compile=False
    )
    settings = load_settings("perception", PerceptionSettings)
    load_vehicles(runtime, settings.vehicles)
    load_pedestrians(runtime, settings.pedestrians)
    net = runtime.vehicle_net
    assert isinstance(net, VehicleNet)
    _assert_detector_is_the_cards(net, "vehicles")
    images = torch.randint(0, 256, (1, 3, 144, 256), dtype=torch.uint8)
    peds, cars = runtime.detect(images)
    assert runtime._stacked is not None and peds is not None and cars is not None


@pytest.mark.slow
def test_the_shipped_vehicle_detector_finds_the_vehicles_of_fresh_episodes():
    """On two expert episodes of town01_busy with route seeds outside its collection (600-669),
    precision and recall of the placed nearest points at the checkpoint's threshold are within a
    margin of the held-out figures."""
    from services.perception.vehicles import VehicleNet

    net = VehicleNet.load(MODELS / "vehicles.safetensors").eval()
    metrics = json.loads((MODELS / "vehicles.metrics.json").read_text())
    best = metrics["by_threshold"][f"{metrics['best_threshold']:.2f}"]
    got = _fresh_detector_figures(net, (902, 903), 400, "vehicles")
    assert sum(got["pedestrians_by_range"]) >= 20  # the episodes do have vehicles in view
    assert got["recall"] >= 0.6 * best["recall"] and got["precision"] >= 0.6 * best["precision"]


def test_every_default_model_path_is_the_shipped_file_from_any_working_directory(tmp_path, monkeypatch):
    """The services' default files are absolute paths into ``<repo>/models`` (one home,
    :data:`services.core.paths.MODELS_DIR`), so a service started outside the repository root
    loads the same shipped files instead of serving an untrained model."""
    from services.cil.service import DEFAULT_CHECKPOINT as CIL
    from services.core.actuation import CALIBRATED_ACTUATION_PATH, DEFAULT_ACTUATION_PATH
    from services.core.paths import MODELS_DIR
    from services.goal_flow.service import DEFAULT_CHECKPOINT as GOAL_FLOW
    from services.perception.int8 import DEFAULT_CALIBRATION
    from services.perception.service import DEFAULT_CHECKPOINT as PERCEPTION
    from services.perception.service import DEFAULT_OCCUPANCY, DEFAULT_PEDESTRIANS

    monkeypatch.chdir(tmp_path)
    assert MODELS_DIR.resolve() == MODELS.resolve()
    defaults = [CIL, CALIBRATED_ACTUATION_PATH, DEFAULT_ACTUATION_PATH, GOAL_FLOW, DEFAULT_CALIBRATION]
    defaults += [PERCEPTION, DEFAULT_OCCUPANCY, DEFAULT_PEDESTRIANS]
    for path in defaults:
        assert path.is_absolute() and path.parent == MODELS_DIR and path.is_file(), path


def test_perception_checkpoint_none_serves_the_untrained_network_on_purpose(tmp_path, monkeypatch):
    """``DGP_PERCEPTION_CHECKPOINT=none``: the untrained network although a shipped one exists;
    ``int8`` cannot be asked of it."""
    from services.perception.service import UNTRAINED_VERSION, PerceptionSettings, load_runtime

    monkeypatch.chdir(tmp_path)
    runtime, version, source = load_runtime(
        PerceptionSettings(checkpoint="none", occupancy="none", precision="fp32", compile=False)
    )
    assert version == source == UNTRAINED_VERSION and runtime.occupancy_net is None
    with pytest.raises(ValueError, match="int8 needs a checkpoint"):
        load_runtime(PerceptionSettings(checkpoint=" None ", precision="int8", compile=False))


def _assert_detector_is_the_cards(net, kind: str) -> None:
    """``net``'s version and threshold are ``models/<kind>.metrics.json``'s, and its version and
    held-out precision / recall at that threshold are in the model card."""
    metrics = json.loads((MODELS / f"{kind}.metrics.json").read_text())
    assert net.model_version == metrics["model_version"]
    assert net.config.score_threshold == metrics["best_threshold"]
    card = (MODELS / "README.md").read_text()
    best = metrics["by_threshold"][f"{metrics['best_threshold']:.2f}"]
    assert net.model_version in card
    assert f"{best['precision']:.3f}" in card and f"{best['recall']:.3f}" in card


def _fresh_detector_figures(net, seeds: tuple[int, ...], max_steps: int, target: str) -> dict:
    """Precision / recall of detector ``net`` at its threshold on town01_busy expert episodes of
    ``seeds`` (``max_steps`` each, outside its training collection), labelled for ``target``."""
    import tempfile

    import torch

    from clients.harness.collect import collect_episode
    from clients.harness.dataset import FORMAT_VERSION, write_episode, write_manifest
    from training.pedestrians import build_cache, evaluate

    with tempfile.TemporaryDirectory() as root:
        episodes = []
        for seed in seeds:
            arrays, meta = collect_episode("town01_busy", seed, max_steps=max_steps)
            name = f"town01_busy_{seed:05d}"
            write_episode(Path(root) / "episodes" / f"{name}.npz", arrays)
            episodes.append({"name": name, "route_seed": seed, **meta})
        write_manifest(
            Path(root), {"format_version": FORMAT_VERSION, "town": "town01_busy", "episodes": episodes}
        )
        cache = build_cache(root, [e["name"] for e in episodes], 10, 10**9, (36, 64), target)
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fresh = evaluate(net, cache, thresholds=(net.config.score_threshold,))
    finally:
        torch.set_num_threads(previous)
    return fresh["by_threshold"][f"{net.config.score_threshold:.2f}"]
