"""`dgp train goal-flow` on tiny data sets: the state stand-in and the frozen perception context
learn, write their outputs and resume; joint fine-tuning of the perception encoder
(``--finetune-perception``) lowers its objective, changes the encoder, writes both checkpoints with
matching versions and resumes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from training import goal_flow as tgf

HORIZON = 20


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from clients.harness import collect

    out = tmp_path_factory.mktemp("gf-data") / "town01"
    argv = ["--town", "town01", "--episodes", "2", "--max-steps", "80", "--out", str(out), "--no-images"]
    assert collect.main(argv) == 0
    return out


def _argv(data: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--data",
        str(data),
        "--context",
        "state",
        "--out",
        str(out),
        "--horizon",
        str(HORIZON),
        "--steps",
        "150",
        "--batch-size",
        "64",
        "--num-goals",
        "16",
        "--eval-every",
        "50",
        "--checkpoint-every",
        "100",
        "--hidden",
        "64,64",
        "--context-encoder",
        "64",
        "--threads",
        "1",
        "--quiet",
        *extra,
    ]


@pytest.fixture(scope="module")
def trained(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("gf-out") / "goal_flow.safetensors"
    assert tgf.main(_argv(data_dir, out)) == 0
    metrics = json.loads(tgf.output_paths(out)["metrics"].read_text())
    return out, metrics


def test_training_lowers_the_nll_and_writes_checkpoint_metrics_args_and_figure(trained):
    from services.goal_flow.model import GoalFlow, read_checkpoint_info

    out, metrics = trained
    paths = tgf.output_paths(out)
    assert metrics["steps"] == 150 and metrics["context"] == "state" and metrics["context_is_stand_in"]
    assert metrics["train_nll_final"] < metrics["train_nll_initial"] - 1.0
    assert len(metrics["train_episodes"]) == 1 and len(metrics["held_out_episodes"]) == 1
    assert set(metrics["train_episodes"]).isdisjoint(metrics["held_out_episodes"])  # split by episode
    assert [h["step"] for h in metrics["history"]] == [50, 100]

    flow = GoalFlow.load(out)
    assert flow.model_version == metrics["model_version"]
    info = read_checkpoint_info(out)
    assert info["horizon_steps"] == str(HORIZON) and info["context"] == "state"

    held = metrics["held_out"]
    assert held["frames"] == 80 - HORIZON and held["k"] == 16
    assert math.isfinite(held["nll"])
    # the best of K samples includes the first one, so it can never be worse
    assert held["min_fde_at_k"] <= held["fde_at_1"]
    assert held["min_ade_at_k"] == held["min_fde_at_k"]  # one goal state: ADE = FDE by definition
    assert 0.0 <= held["coverage"] <= 1.0 and held["baseline_fde"] > 0.0

    args = tgf.Args(**json.loads(paths["args"].read_text()))
    assert args.horizon == HORIZON and args.context == "state"
    assert paths["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert paths["state"].exists()


def test_the_service_reads_the_trained_checkpoint_and_its_horizon(trained):
    from services.goal_flow.service import load_sampler

    out, metrics = trained
    sampler = load_sampler(out, num_goals=5, seed=1)
    assert sampler.model_version == metrics["model_version"]
    assert sampler.horizon_steps == HORIZON and sampler.horizon_s == pytest.approx(1.0)


def test_the_service_refuses_a_checkpoint_trained_on_another_step(trained, tmp_path):
    """The checkpoint's ``dt_s`` is the step its ``horizon_steps`` count in: a flow trained at
    10 Hz would put its goals at the wrong time in the 20 Hz stack, so it is refused by name."""
    import shutil

    from services.goal_flow.service import load_sampler
    from services.runtime.checkpoints import add_metadata

    other = tmp_path / "goal_flow_10hz.safetensors"
    shutil.copy(trained[0], other)
    add_metadata(other, {"dt_s": "0.1"})
    with pytest.raises(ValueError, match=r"trained on steps of 0\.1 s"):
        load_sampler(other, num_goals=5, seed=1)
    add_metadata(other, {"dt_s": "fast"})
    with pytest.raises(ValueError, match="bad dt_s metadata"):
        load_sampler(other, num_goals=5, seed=1)


def test_resume_continues_from_the_saved_step(trained, data_dir, tmp_path):
    import shutil

    src = tgf.output_paths(trained[0])
    out = tmp_path / "goal_flow.safetensors"
    shutil.copy(src["state"], tgf.output_paths(out)["state"])
    argv = _argv(data_dir, out, "--resume")
    argv[argv.index("--steps") + 1] = "170"
    assert tgf.main(argv) == 0
    metrics = json.loads(tgf.output_paths(out)["metrics"].read_text())
    assert metrics["steps"] == 170
    assert metrics["train_nll_initial"] is None  # not re-measured: training did not start afresh
    assert [h["step"] for h in metrics["history"]] == [50, 100]


def test_state_context_is_256_d_and_zero_padded(data_dir):
    from clients.harness.dataset import iter_samples
    from services.core.frenet import states_to_frenet
    from services.core.spline import CubicSplinePath

    sample = next(iter(iter_samples(data_dir, horizon=HORIZON, images=False)))
    path = CubicSplinePath(sample.waypoints_xy_m)
    ego_f = states_to_frenet(path, sample.ego_state)
    vec = tgf.state_context(sample.ego_state, sample.waypoints_xy_m, sample.target_speed_mps, path, ego_f)
    p = sample.waypoints_xy_m.shape[0]
    used = 2 + 2 * p + p + 20 + 2
    assert vec.shape == (256,) and vec.dtype == np.float32
    assert np.all(vec[used:] == 0.0) and np.any(vec[:used] != 0.0)
    assert vec[0] == pytest.approx(sample.ego_state[2] / 10.0)


def test_finetuning_needs_the_perception_context(data_dir, capsys):
    with pytest.raises(SystemExit):
        tgf.parse_args(["--data", str(data_dir), "--context", "state", "--finetune-perception"])
    assert "needs --context perception" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tgf.parse_args(["--data", str(data_dir)])  # perception context without a checkpoint
    assert "--context state" in capsys.readouterr().err


# --------------------------------------------------------------------- perception context

IMAGE_STEPS = 40
IMAGE_HORIZON = 8
TINY_PERCEPTION = dict(
    bev_x_max_m=16.0,
    bev_y_min_m=-8.0,
    bev_y_max_m=8.0,
    bev_resolution_m=1.0,
    voxel_layers=2,
    resnet_channels=16,
    attention_channels=8,
    encoder_channels=(16, 32),
    encoder_hidden=64,
    embedding_dim=32,  # the flow's context size follows the perception's embedding size
    decoder_height_px=16,
    decoder_width_px=32,
    decoder_channels=16,
)


@pytest.fixture(scope="module")
def image_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from clients.harness import collect

    out = tmp_path_factory.mktemp("gf-img") / "town01"
    argv = ["--town", "town01", "--episodes", "2", "--max-steps", str(IMAGE_STEPS), "--out", str(out)]
    assert collect.main([*argv, "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def perception_ckpt(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """An untrained tiny perception checkpoint (144 x 256 images, as collected)."""
    import torch

    from services.perception.model import PerceptionConfig, PerceptionNet

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("gf-perception") / "perception.safetensors"
    version = PerceptionNet(PerceptionConfig(**TINY_PERCEPTION), load_pretrained=False).save(path)
    return path, version


def _perception_argv(data: Path, out: Path, perception: Path, steps: int, *extra: str) -> list[str]:
    argv = _argv(data, out, "--context", "perception", "--perception", str(perception), *extra)
    argv[argv.index("--horizon") + 1] = str(IMAGE_HORIZON)
    argv[argv.index("--steps") + 1] = str(steps)
    return argv


def test_perception_context_uses_the_frozen_encoder_and_records_its_version(
    image_data, perception_ckpt, tmp_path
):
    from services.goal_flow.model import read_checkpoint_info

    perception, version = perception_ckpt
    out = tmp_path / "goal_flow.safetensors"
    assert tgf.main(_perception_argv(image_data, out, perception, 10, "--no-figure")) == 0
    metrics = json.loads(tgf.output_paths(out)["metrics"].read_text())
    assert metrics["context"] == "perception" and not metrics["context_is_stand_in"]
    assert metrics["perception_model_version"] == version and not metrics["finetuned_perception"]
    assert read_checkpoint_info(out)["perception_model_version"] == version
    assert metrics["held_out"]["frames"] == IMAGE_STEPS - IMAGE_HORIZON
    assert not tgf.output_paths(out)["perception"].exists()


FINETUNE_STEPS = 8


def _finetune_argv(data: Path, out: Path, perception: Path, steps: int = FINETUNE_STEPS) -> list[str]:
    return _perception_argv(
        data,
        out,
        perception,
        steps,
        "--finetune-perception",
        "--finetune-batch-size",
        "4",
        "--finetune-shuffle-buffer",
        "16",
        "--finetune-lr",
        "1e-3",
        "--finetune-warmup-steps",
        "2",
        "--finetune-vae-weight",
        "0.5",
        "--finetune-precision",
        "fp32",
        "--eval-every",
        "4",
        "--checkpoint-every",
        "4",
        "--num-goals",
        "8",
        "--no-figure",
    )


@pytest.fixture(scope="module")
def finetuned(image_data, perception_ckpt, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("gf-ft") / "goal_flow.safetensors"
    assert tgf.main(_finetune_argv(image_data, out, perception_ckpt[0])) == 0
    return out, json.loads(tgf.output_paths(out)["metrics"].read_text())


def test_finetuning_lowers_its_objective_and_changes_the_encoder(finetuned, perception_ckpt):
    from services.perception.model import PerceptionNet

    out, metrics = finetuned
    assert metrics["finetuned_perception"] and metrics["steps"] == FINETUNE_STEPS
    ft = metrics["finetune"]
    before, after = ft["probe_initial"], ft["probe_final"]
    assert ft["probe_frames"] == 4 and ft["training_precision"] == "fp32"
    assert after["loss"] < before["loss"], (before, after)
    for probe in (before, after):  # the objective is NLL + w * VAE loss
        assert probe["loss"] == pytest.approx(probe["nll"] + 0.5 * probe["vae_loss"], rel=1e-5, abs=1e-5)
    assert metrics["train_nll_initial"] is None and metrics["train_nll_final"] is None
    assert [h["step"] for h in metrics["history"]] == [4]
    assert math.isfinite(metrics["history"][0]["held_out_nll"])

    initial = PerceptionNet.load(perception_ckpt[0]).state_dict()
    tuned = PerceptionNet.load(tgf.output_paths(out)["perception"]).state_dict()
    # every trained stage moved, the ResNet's first convolution included (beyond float16 rounding)
    for name in ("backbone.resnet.conv1.weight", "encoder.mean.weight", "decoder.project.0.weight"):
        assert float((tuned[name] - initial[name]).abs().max()) > 1e-3, name


def test_finetuning_writes_both_checkpoints_with_matching_versions(finetuned, perception_ckpt, image_data):
    import torch

    from services.goal_flow.model import GoalFlow, read_checkpoint_info
    from services.perception.inference import PerceptionRuntime
    from services.perception.model import read_checkpoint_info as read_perception_info

    out, metrics = finetuned
    paths = tgf.output_paths(out)
    tuned = read_perception_info(paths["perception"])["model_version"]
    assert metrics["perception_checkpoint"] == str(paths["perception"])
    assert metrics["perception_initial_model_version"] == perception_ckpt[1] != tuned
    assert metrics["perception_model_version"] == tuned
    assert read_checkpoint_info(out)["perception_model_version"] == tuned
    assert GoalFlow.load(out).model_version == metrics["model_version"]

    # the held-out NLL is that of contexts from the fine-tuned checkpoint, as the service embeds them
    runtime = PerceptionRuntime.from_checkpoint(paths["perception"], compile=False)
    args = tgf.Args(**json.loads(paths["args"].read_text()))
    held = tgf.load_goal_data(args, metrics["held_out_episodes"], runtime, progress=False)
    flow = GoalFlow.load(out)
    with torch.no_grad():
        nll = float(-flow.log_prob(torch.as_tensor(held.goals), torch.as_tensor(held.context)).mean())
    assert metrics["held_out"]["nll"] == pytest.approx(nll, rel=1e-4, abs=1e-4)
    assert held.context.shape == (IMAGE_STEPS - IMAGE_HORIZON, TINY_PERCEPTION["embedding_dim"])


def test_finetuning_resumes_with_the_perception_weights_and_optimiser(
    finetuned, perception_ckpt, image_data, tmp_path
):
    import shutil

    import torch

    src = tgf.output_paths(finetuned[0])
    state = torch.load(src["state"], weights_only=True)
    assert state["step"] == FINETUNE_STEPS and len(state["losses"]) == FINETUNE_STEPS
    assert len(state["opt"]["param_groups"]) == 2  # flow, perception
    assert state["perception_initial_model_version"] == perception_ckpt[1]

    # resuming at the saved step reproduces the same models: the state holds what was saved
    same = tmp_path / "same" / "goal_flow.safetensors"
    same.parent.mkdir()
    shutil.copy(src["state"], tgf.output_paths(same)["state"])
    assert tgf.main([*_finetune_argv(image_data, same, perception_ckpt[0]), "--resume"]) == 0
    again = json.loads(tgf.output_paths(same)["metrics"].read_text())
    assert again["perception_model_version"] == finetuned[1]["perception_model_version"]
    assert again["model_version"] == finetuned[1]["model_version"]
    assert again["finetune"]["probe_initial"] is None  # not re-measured

    # and continuing trains both further
    more = tmp_path / "more" / "goal_flow.safetensors"
    more.parent.mkdir()
    shutil.copy(src["state"], tgf.output_paths(more)["state"])
    argv = _finetune_argv(image_data, more, perception_ckpt[0], steps=FINETUNE_STEPS + 2)
    assert tgf.main([*argv, "--resume"]) == 0
    resumed = json.loads(tgf.output_paths(more)["metrics"].read_text())
    assert resumed["steps"] == FINETUNE_STEPS + 2
    assert [h["step"] for h in resumed["history"]] == [4]  # kept from the first run; 9, 10 not due
    assert resumed["perception_model_version"] != finetuned[1]["perception_model_version"]
    assert resumed["perception_initial_model_version"] == perception_ckpt[1]
    assert torch.load(tgf.output_paths(more)["state"], weights_only=True)["step"] == FINETUNE_STEPS + 2


def test_finetune_loss_is_one_encoder_pass_and_the_nll_reaches_the_encoder(image_data, perception_ckpt):
    """With the VAE weight 0 the objective is the NLL alone: its gradient reaches the encoder's
    first layers and leaves the VAE decoder untouched; ``m`` is the encoder's posterior mean."""
    import torch

    from clients.harness.dataset import iter_samples, read_manifest
    from services.goal_flow.model import GoalFlow, GoalFlowConfig
    from services.perception.model import PerceptionNet
    from training.perception import make_batch

    net = PerceptionNet.load(perception_ckpt[0]).train()
    flow = GoalFlow(GoalFlowConfig(context_dim=TINY_PERCEPTION["embedding_dim"], hidden_features=(16,)))
    samples = [s for _, s in zip(range(3), iter_samples(image_data, horizon=IMAGE_HORIZON), strict=False)]
    goals = torch.as_tensor(np.stack([tgf._frame_goal(s)[0] for s in samples]), dtype=torch.float32)
    flow.fit_normaliser(goals.numpy())
    cameras = {e["name"]: e["camera"] for e in read_manifest(image_data)["episodes"]}
    batch = make_batch(samples, cameras, (16, 32))
    args = tgf.Args(finetune_vae_weight=0.0)
    loss, terms, m = tgf._finetune_loss(net, flow, batch, goals, args, "fp32")
    assert float(loss.detach()) == pytest.approx(float(terms["nll"].detach()))
    assert float(terms["vae_loss"].detach()) > 0.0  # computed (and reported) even at weight 0
    loss.backward()
    assert float(net.backbone.resnet.conv1.weight.grad.abs().max()) > 0.0
    assert float(net.encoder.mean.weight.grad.abs().max()) > 0.0
    assert all(p.grad is None or not p.grad.any() for p in net.decoder.parameters())
    with torch.no_grad():
        mean = net.encode(
            batch["image"],
            batch["camera"],
            batch["waypoints_vehicle"],
            batch["speed_mps"],
            batch["target_speed_mps"],
        ).mean
    torch.testing.assert_close(m.detach(), mean, rtol=1e-5, atol=1e-5)

    # under bf16 autocast the embedding handed to the flow is float32 and the loss finite
    loss16, _, m16 = tgf._finetune_loss(net, flow, batch, goals, args, "bf16")
    assert m16.dtype == torch.float32 and math.isfinite(float(loss16.detach()))


def test_finetune_batches_carry_goals_and_own_their_images(image_data):
    from clients.harness.dataset import read_manifest, split_episodes

    args = tgf.Args(
        data=str(image_data), horizon=IMAGE_HORIZON, finetune_batch_size=5, finetune_shuffle_buffer=8
    )
    train_eps, _ = split_episodes(read_manifest(image_data), args.holdout_fraction, args.split_seed)
    stream = tgf._finetune_batches(args, train_eps, np.random.default_rng(0))
    seen = set()
    for _ in range(8):  # more than one epoch of the 32 training frames
        samples, goals = next(stream)
        assert len(samples) == 5 and goals.shape == (5, 4)
        for sample, goal in zip(samples, goals, strict=True):
            assert sample.episode in train_eps and sample.next_image is not None
            assert sample.image.base is None and sample.next_image.base is None  # copies, not views
            np.testing.assert_array_equal(goal, tgf._frame_goal(sample)[0])
            seen.add(sample.t)
    assert len(seen) > 16  # shuffled across the episode, not its first frames only


def test_junction_flags_follow_the_towns_junction_areas():
    from clients.sim.towns import get_town

    poly = np.asarray(get_town("town01").junction_polygons[0])[:, :2]
    centre = poly.mean(axis=0)
    # a straight route through the junction's centre, the ego 15 m before it; and one far away
    near_wp = centre + np.column_stack([np.arange(-15.0, 25.0, 2.0), np.zeros(20)])
    far_wp = near_wp + np.array([0.0, 1000.0])
    ego_near = np.array([*near_wp[0], 5.0, 0.0])
    ego_far = np.array([*far_wp[0], 5.0, 0.0])
    args = tgf.Args(junction_source="town", junction_lookahead_m=20.0)
    flags = tgf.junction_flags(args, {"town": "town01"}, [near_wp, far_wp], [ego_near, ego_far], np.zeros(2))
    assert flags.tolist() == [True, False]
    short = tgf.Args(junction_source="town", junction_lookahead_m=5.0)  # the junction is 15 m ahead
    assert not tgf.junction_flags(short, {"town": "town01"}, [near_wp], [ego_near], np.zeros(1))[0]
    curv = tgf.Args(junction_source="auto", junction_curvature=0.05)  # no town: curvature threshold
    assert tgf.junction_flags(curv, {}, [near_wp] * 2, [ego_near] * 2, np.array([0.1, 0.01])).tolist() == [
        True,
        False,
    ]
    # a mixed folder: each frame is judged on its own episode's roads (town01_busy is town01's map;
    # abnormal_turns has other junctions), whatever the manifest's first town is
    other = np.asarray(get_town("abnormal_turns").junction_polygons[5])[:, :2].mean(axis=0)
    other_wp = other + np.column_stack([np.arange(-15.0, 25.0, 2.0), np.zeros(20)])
    ego_other = np.array([*other_wp[0], 5.0, 0.0])
    wps, egos = [near_wp, near_wp, other_wp], [ego_near, ego_near, ego_other]
    names = ["town01_busy_00400", "town01_00003", "abnormal_turns_00001"]
    mixed = tgf.junction_flags(args, {"town": "town01_busy"}, wps, egos, np.zeros(3), names)
    assert mixed.tolist() == [True, True, True]
    assert not tgf.junction_flags(args, {"town": "town01"}, [other_wp], [ego_other], np.zeros(1))[
        0
    ]  # not town01's
    with pytest.raises(ValueError, match="unknown town 'nowhere'"):
        tgf.junction_flags(args, {"town": "town01"}, [near_wp], [ego_near], np.zeros(1), ["nowhere_00001"])


def test_goal_flow_training_refuses_episodes_the_expert_did_not_drive(data_dir, tmp_path, capsys):
    """An on-policy episode's future is the learned agent's, not a demonstration: with every
    episode marked ``driver: dgp`` there is nothing to imitate (a clear error, nothing written)."""
    import shutil

    from clients.harness.dataset import read_manifest, write_manifest

    copy = tmp_path / "onp"
    shutil.copytree(data_dir, copy)
    manifest = read_manifest(copy)
    for entry in manifest["episodes"]:
        entry["driver"] = "dgp"
    write_manifest(copy, manifest)
    out = tmp_path / "gf.safetensors"
    assert tgf.main(_argv(copy, out)) == 2
    captured = capsys.readouterr()
    assert "skipping 2 episodes not driven by the expert" in captured.out
    assert "no expert-driven episodes" in captured.err
    assert not out.exists()


def test_on_policy_episodes_with_goal_labels_join_the_training_set(data_dir, tmp_path, capsys):
    """``--on-policy``: episodes another driver drove that carry expert goal labels at the
    flow's horizon train too (never held out); without the flag they are skipped."""
    import shutil

    from clients.harness import collect
    from clients.harness.dataset import read_manifest, write_manifest

    data = tmp_path / "mixed"
    shutil.copytree(data_dir, data)
    argv = ["--town", "town01", "--episodes", "1", "--seed-start", "9", "--max-steps", "80", "--no-images"]
    labels = ["--goal-labels-every", "3", "--goal-label-horizon", str(HORIZON)]
    assert collect.main([*argv, *labels, "--out", str(data), "--quiet"]) == 0
    manifest = read_manifest(data)
    (entry,) = [e for e in manifest["episodes"] if e["name"] == "town01_00009"]
    entry["driver"] = "dgp"  # the expert drove it, with noise; it stands in for an on-policy episode
    write_manifest(data, manifest)

    out = tmp_path / "plain.safetensors"
    assert tgf.main(_argv(data, out, "--steps", "20")) == 0
    plain = json.loads(tgf.output_paths(out)["metrics"].read_text())
    assert "town01_00009" not in plain["train_episodes"] and "skipping 1 episodes" in capsys.readouterr().out
    out = tmp_path / "onp.safetensors"
    assert tgf.main(_argv(data, out, "--steps", "20", "--on-policy")) == 0
    onp = json.loads(tgf.output_paths(out)["metrics"].read_text())
    assert "town01_00009" in onp["train_episodes"]
    assert (
        onp["train_frames"] > plain["train_frames"]
        and onp["held_out"]["frames"] == plain["held_out"]["frames"]
    )


def test_a_folder_led_by_a_training_town_on_another_map_trains_and_draws_its_figure(tmp_path):
    """A folder whose first town is ``town01_busy`` (town01's roads in dense traffic): junction
    flags and the figure use each frame's own road map (this crashed once, after the checkpoint)."""
    from clients.harness import collect

    data = tmp_path / "busy"
    argv = ["--town", "town01_busy", "--episodes", "2", "--max-steps", "80", "--no-images", "--quiet"]
    assert collect.main([*argv, "--out", str(data)]) == 0
    out = tmp_path / "goal_flow.safetensors"
    assert tgf.main(_argv(data, out, "--steps", "20")) == 0
    assert tgf.output_paths(out)["figure"].stat().st_size > 0


def test_a_second_run_reads_the_frozen_embeddings_from_the_cache(
    image_data, perception_ckpt, tmp_path, monkeypatch
):
    """The frozen encoder's embeddings are kept under <data>/embeddings/ and reused: the second
    run computes none and trains to the same held-out figures; a re-written episode archive
    invalidates its own file only, and --no-embedding-cache neither reads nor writes."""
    import os
    import shutil

    data = tmp_path / "data"
    shutil.copytree(image_data, data, ignore=shutil.ignore_patterns("embeddings"))
    perception, version = perception_ckpt
    embedded = []
    real_embed = tgf.embed_frames
    monkeypatch.setattr(tgf, "embed_frames", lambda *a: embedded.append(len(a[1])) or real_embed(*a))
    runs, counts = [], []
    for name in ("first", "second"):
        out = tmp_path / name / "goal_flow.safetensors"
        assert tgf.main(_perception_argv(data, out, perception, 10, "--no-figure")) == 0
        runs.append(json.loads(tgf.output_paths(out)["metrics"].read_text())["held_out"])
        counts.append(sum(embedded))
        embedded.clear()
    (folder,) = (data / "embeddings").iterdir()
    assert folder.name.startswith(version) and len(list(folder.glob("*.npz"))) == 2
    assert counts[0] == 2 * (IMAGE_STEPS - IMAGE_HORIZON) and counts[1] == 0
    assert runs[0] == runs[1]

    from training.embedding_cache import EmbeddingCache

    episode = sorted(p.stem for p in (data / "episodes").glob("*.npz"))[0]
    archive = data / "episodes" / f"{episode}.npz"
    cache = EmbeddingCache(data, *folder.name.rsplit("-", 1))
    assert cache.get(episode, 0) is not None
    os.utime(archive, ns=(archive.stat().st_atime_ns, archive.stat().st_mtime_ns + 10**9))
    assert EmbeddingCache(data, *folder.name.rsplit("-", 1)).get(episode, 0) is None

    shutil.rmtree(data / "embeddings")
    out = tmp_path / "uncached" / "goal_flow.safetensors"
    assert tgf.main(_perception_argv(data, out, perception, 10, "--no-figure", "--no-embedding-cache")) == 0
    assert not (data / "embeddings").exists()


def test_perception_precision_picks_the_embedding_path_and_keys_the_cache(
    image_data, perception_ckpt, tmp_path, capsys
):
    """--perception-precision int8 embeds through the service's int8 path (built from the
    shipped calibration frames), records it, and caches apart from fp32; bad values are refused."""
    import shutil

    with pytest.raises(SystemExit):
        tgf.parse_args(["--data", str(image_data), "--perception", "x", "--perception-precision", "fp16"])
    assert "--perception-precision must be" in capsys.readouterr().err

    data = tmp_path / "data"
    shutil.copytree(image_data, data, ignore=shutil.ignore_patterns("embeddings"))
    perception, version = perception_ckpt
    precisions = []
    for precision in ("fp32", "int8"):
        out = tmp_path / precision / "goal_flow.safetensors"
        argv = _perception_argv(data, out, perception, 4, "--no-figure", "--perception-precision", precision)
        assert tgf.main(argv) == 0
        precisions.append(json.loads(tgf.output_paths(out)["metrics"].read_text())["encoder_precision"])
    assert precisions == ["fp32", "int8"]
    assert sorted(p.name for p in (data / "embeddings").iterdir()) == [f"{version}-fp32", f"{version}-int8"]
