import numpy as np
import pytest

from clients.harness.collect import OrnsteinUhlenbeck, collect_episode, main
from clients.harness.dataset import iter_samples, load_episode, read_manifest, split_episodes, write_episode


def test_ou_noise_has_the_stationary_std():
    ou = OrnsteinUhlenbeck(sigma=0.2, tau_s=0.5, dt_s=0.05, dims=2, rng=np.random.default_rng(0))
    draws = np.array([ou() for _ in range(20000)])
    assert draws.std(axis=0) == pytest.approx([0.2, 0.2], rel=0.1)
    lag1 = np.corrcoef(draws[:-1, 0], draws[1:, 0])[0, 1]
    assert lag1 == pytest.approx(np.exp(-0.05 / 0.5), abs=0.02)


def test_collect_writes_a_loadable_data_set_and_resumes(tmp_path):
    out = tmp_path / "data"
    assert (
        main(["--episodes", "2", "--max-steps", "50", "--out", str(out), "--quiet", "--noise-std", "0.1"])
        == 0
    )
    manifest = read_manifest(out)
    names = [e["name"] for e in manifest["episodes"]]
    assert names == ["town01_00000", "town01_00001"]
    ep = load_episode(out, names[0])
    assert ep["images"].shape == (50, 144, 256, 3) and ep["images"].dtype == np.uint8
    assert ep["ego_states"].shape == (50, 4)
    assert ep["waypoints_xy_m"].shape == (50, 20, 2)
    # noise changes what is applied, not the labels
    assert not np.allclose(ep["applied_controls"], ep["expert_controls"])
    mtime = (out / "episodes" / f"{names[0]}.npz").stat().st_mtime_ns
    assert main(["--episodes", "2", "--max-steps", "50", "--out", str(out), "--quiet"]) == 0
    assert (out / "episodes" / f"{names[0]}.npz").stat().st_mtime_ns == mtime  # resumed, not rewritten
    # a second training town joins the folder: its episodes by their own names, both towns listed
    args = ["--town", "town01_hills", "--episodes", "1", "--max-steps", "20", "--no-images", "--quiet"]
    assert main([*args, "--out", str(out)]) == 0
    mixed = read_manifest(out)
    assert [e["name"] for e in mixed["episodes"]] == [*names, "town01_hills_00000"]
    assert mixed["towns"] == ["town01", "town01_hills"] and mixed["town"] == "town01"
    assert (out / "episodes" / f"{names[0]}.npz").stat().st_mtime_ns == mtime

    samples = list(iter_samples(out, [names[0]], horizon=10, history=4))
    assert len(samples) == 40
    s = samples[5]
    np.testing.assert_array_equal(s.goal_state, ep["ego_states"][s.t + 10])
    np.testing.assert_array_equal(s.future_states, ep["ego_states"][s.t + 1 : s.t + 11])
    np.testing.assert_array_equal(s.next_image, ep["images"][s.t + 1])
    assert s.history.shape == (4, 4)
    np.testing.assert_array_equal(s.history[-1], s.ego_state)


def test_state_only_collection_is_deterministic():
    a, meta = collect_episode("town01", 3, images=False, max_steps=40)
    b, _ = collect_episode("town01", 3, images=False, max_steps=40)
    assert "images" not in a and meta["steps"] == 40
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_split_is_by_episode_and_reproducible():
    manifest = {"episodes": [{"name": f"e{i}"} for i in range(10)]}
    train, held = split_episodes(manifest, 0.2, seed=1)
    assert len(held) == 2 and not set(train) & set(held) and len(train) + len(held) == 10
    assert split_episodes(manifest, 0.2, seed=1) == (train, held)


def test_bad_data_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="no manifest"):
        read_manifest(tmp_path)
    with pytest.raises(ValueError, match="lacks arrays"):
        write_episode(tmp_path / "x.npz", {"ego_states": np.zeros((3, 4))})


def test_iter_interleaved_yields_every_step_once_mixing_episodes_with_copied_images(tmp_path):
    """Each step once per epoch, episodes interleaved, images not views of the episode archive."""
    from clients.harness import collect
    from clients.harness.dataset import iter_interleaved, iter_samples, read_manifest

    assert (
        collect.main(["--town", "town01", "--episodes", "2", "--max-steps", "30", "--out", str(tmp_path)])
        == 0
    )
    episodes = [e["name"] for e in read_manifest(tmp_path)["episodes"]]
    got = list(
        iter_interleaved(tmp_path, episodes, np.random.default_rng(0), mix_episodes=2, horizon=5, history=2)
    )
    want = [(s.episode, s.t) for s in iter_samples(tmp_path, episodes, horizon=5, history=2, images=False)]
    assert sorted((s.episode, s.t) for s in got) == sorted(want)
    assert {s.episode for s in got[: len(got) // 2]} == set(episodes)
    assert all(s.image.base is None and s.next_image.base is None for s in got)


def test_successes_only_drops_the_episodes_the_expert_did_not_finish(tmp_path, capsys) -> None:
    out = tmp_path / "ds"
    # 20 steps end every episode at the step limit: a timeout, not a demonstration of the route
    args = ["--town", "town01_busy", "--episodes", "2", "--max-steps", "20", "--no-images", "--quiet"]
    assert main([*args, "--successes-only", "--out", str(out)]) == 0
    manifest = read_manifest(out)
    assert manifest["episodes"] == [] and not list((out / "episodes").glob("*.npz"))
    assert "dropped 2 the expert did not finish: town01_busy_00000 (timeout)" in capsys.readouterr().out
    assert main([*args, "--out", str(out)]) == 0  # without the flag the timeouts are kept
    assert [e["termination"] for e in read_manifest(out)["episodes"]] == ["timeout", "timeout"]


def test_on_policy_episodes_drive_as_dgp_trace_does_and_keep_the_experts_labels(tmp_path) -> None:
    """``--driver dgp``: the learned agent's commands are applied (the episode is the one ``dgp
    trace`` drives for that town and seed), the expert's command at each visited state is the
    label, and the manifest says who drove."""
    import json

    from clients.harness.trace import trace_episode

    out = tmp_path / "onp"
    steps = 12
    argv = ["--driver", "dgp", "--town", "town01", "--episodes", "1", "--seed-start", "5"]
    assert main([*argv, "--max-steps", str(steps), "--out", str(out), "--quiet"]) == 0
    (entry,) = read_manifest(out)["episodes"]
    assert entry["driver"] == "dgp" and entry["noise_std"] == 0.0
    arrays = load_episode(out, entry["name"])
    log = tmp_path / "trace.jsonl"
    with log.open("w") as fh:
        trace_episode("town01", 5, 5, max_steps=steps, out=fh)
    speeds = [json.loads(line)["speed_mps"] for line in log.read_text().splitlines()]
    np.testing.assert_allclose(arrays["ego_states"][:, 2], speeds, atol=1e-3)
    # the agent drove: its commands are not the expert's labels at the same states
    assert np.abs(arrays["applied_controls"] - arrays["expert_controls"]).max() > 0.05
    assert arrays["actors"].shape == (steps, 48, 7)


def test_on_policy_options_are_checked(capsys) -> None:
    for extra in (["--no-images"], ["--successes-only"]):
        with pytest.raises(SystemExit):
            main(["--driver", "dgp", "--episodes", "1", "--out", "/nonexistent", *extra])
    assert "needs the camera" in capsys.readouterr().err


def test_expert_episodes_keeps_only_what_the_expert_drove() -> None:
    from clients.harness.dataset import expert_episodes

    manifest = {
        "format_version": 1,
        "episodes": [{"name": "a"}, {"name": "b", "driver": "expert"}, {"name": "c", "driver": "dgp"}],
    }
    kept, others = expert_episodes(manifest)
    assert [e["name"] for e in kept["episodes"]] == ["a", "b"] and others == ["c"]
    assert len(manifest["episodes"]) == 3  # the input is not changed


def test_expert_goal_labels_are_the_experts_own_future_when_it_drives() -> None:
    """A goal label rolls the expert out on a copy of the simulator: where the expert itself drives
    (no noise) the label of step t is exactly the episode's state at t + horizon, and NaN where
    the copy's episode ends first (here: the step limit)."""
    arrays, meta = collect_episode(
        "town01", 3, images=False, noise_std=0.0, max_steps=90, goal_labels_every=10, goal_label_horizon=20
    )
    labels, states = arrays["expert_goal_states"], arrays["ego_states"]
    assert meta["goal_labels"] == {"every": 10, "horizon_steps": 20} and labels.shape == (90, 4)
    labelled = np.flatnonzero(np.all(np.isfinite(labels), axis=1))
    assert list(labelled) == list(range(0, 70, 10))  # 70 + 20 reaches the step limit: no label
    np.testing.assert_allclose(labels[labelled], states[labelled + 20], rtol=0, atol=1e-9)
    assert np.isnan(labels[np.setdiff1d(np.arange(90), labelled)]).all()


def test_iter_samples_takes_the_goal_labels_where_asked(tmp_path) -> None:
    assert main(["--town", "town01", "--episodes", "1", "--max-steps", "60", "--no-images", "--quiet",
                 "--noise-std", "0.3", "--goal-labels-every", "7", "--out", str(tmp_path)]) == 0  # fmt: skip
    (entry,) = read_manifest(tmp_path)["episodes"]
    labels = load_episode(tmp_path, entry["name"])["expert_goal_states"]
    plain = list(iter_samples(tmp_path, horizon=40, images=False))
    assert [s.t for s in plain] == list(range(20))  # the episode's own future, 40 steps on
    labelled = list(iter_samples(tmp_path, horizon=40, images=False, goal_labels=True))
    assert [s.t for s in labelled] == [0, 7, 14]  # 21 + 40 > 60: the step limit ends the copy first
    for sample in labelled:
        np.testing.assert_array_equal(sample.goal_state, labels[sample.t])
    # the stride thins in time, not in labels: labels 7 apart pass a stride of 7, a stride of 14 keeps every other
    assert [s.t for s in iter_samples(tmp_path, horizon=40, images=False, stride=7, goal_labels=True)] == [
        0,
        7,
        14,
    ]
    assert [s.t for s in iter_samples(tmp_path, horizon=40, images=False, stride=14, goal_labels=True)] == [
        0,
        14,
    ]


def test_two_collects_into_one_folder_keep_each_others_episodes(tmp_path) -> None:
    """Two ``dgp collect`` processes filling one folder at once: each re-reads the manifest under a
    lock before it adds an episode, so neither overwrites what the other added since it started."""
    import subprocess
    import sys

    out = tmp_path / "data"
    common = ["--episodes", "3", "--max-steps", "30", "--no-images", "--quiet", "--out", str(out)]
    procs = [
        subprocess.Popen([sys.executable, "-m", "clients.harness.collect", "--town", town, *common])
        for town in ("town01", "town01_hills")
    ]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    manifest = read_manifest(out)
    names = sorted(e["name"] for e in manifest["episodes"])
    assert names == [f"{town}_0000{i}" for town in ("town01", "town01_hills") for i in range(3)]
    assert manifest["towns"] == ["town01", "town01_hills"]
    for name in names:
        assert load_episode(out, name)["ego_states"].shape == (30, 4)
