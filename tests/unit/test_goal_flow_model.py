"""Goal flow: mathematical properties of the conditional flow (in zuko's spirit) and its checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from services.goal_flow.model import (
    GoalFlow,
    GoalFlowConfig,
    GoalNormaliser,
    read_checkpoint_info,
)

FLOWS = ("maf", "nsf")
GOAL_MEAN = torch.tensor([20.0, 0.5, 8.0, 0.05])
GOAL_STD = torch.tensor([6.0, 1.2, 2.5, 0.1])


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small tensors: two OpenMP threads on a busy 2-core machine are up to 30x slower than one."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _small(flow: str, **kw) -> GoalFlowConfig:
    return GoalFlowConfig(flow=flow, hidden_features=(32, 32), context_encoder=(32,), **kw)


def _random_model(flow: str, seed: int = 0, dim: int = 4, double: bool = False) -> GoalFlow:
    """A flow with perturbed weights, strong coupling between features and a non-identity normaliser.

    At zuko's initialisation each transform barely depends on the earlier features; a unit-scale
    goal block in every hyper-network's first layer makes the autoregressive structure matter.
    """
    torch.manual_seed(seed)
    model = GoalFlow(_small(flow, goal_dim=dim))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
        for t in model.flow.transform.transforms:
            first = t.hyper[0]
            first.weight[:, :dim] = torch.randn(first.weight.shape[0], dim)
        model.normaliser.mean.copy_(GOAL_MEAN[:dim])
        model.normaliser.std.copy_(GOAL_STD[:dim])
    return model.double() if double else model


def _goals(n: int, seed: int, dim: int = 4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return GOAL_MEAN[:dim] + GOAL_STD[:dim] * torch.randn(n, dim, generator=g)


# ----------------------------------------------------------------------------- (a) invertibility
@pytest.mark.parametrize("flow", FLOWS)
def test_transform_then_inverse_returns_input(flow: str) -> None:
    model = _random_model(flow)
    x = _goals(64, seed=1)
    c = torch.randn(64, 256)
    with torch.no_grad():
        z, _ = model.transform(x, c)
        back = model.inverse(z, c)
    assert not torch.allclose(z, model.normaliser(x), atol=1e-2)  # the flow is not the identity
    torch.testing.assert_close(back, x, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("flow", FLOWS)
def test_fast_sampler_matches_zuko_inverse(flow: str) -> None:
    """ConditionedGoalFlow (context folded into the first layer) gives zuko's inverse of the same z."""
    model = _random_model(flow)
    c = torch.randn(256)
    goals, _ = model.sample(c, 32, generator=torch.Generator().manual_seed(5))
    z = torch.randn(32, 4, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        reference = model.inverse(z, c)
        z_back, _ = model.transform(goals, c)
    torch.testing.assert_close(goals, reference, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(z_back, z, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("flow", FLOWS)
def test_batched_sampling_gives_each_context_its_own_serial_draws(flow: str) -> None:
    """condition_batch(B contexts).sample(K) == B calls of condition(c_b).sample(K) in turn on
    one generator: same base noise (K x 4 = 64 numbers, a multiple of 16), same goals and
    log-densities; and each row is a draw of its own context, not a neighbour's."""
    model = _random_model(flow)
    contexts = torch.randn(3, 256, generator=torch.Generator().manual_seed(2))
    batch_goals, batch_lp = model.condition_batch(contexts).sample(16, torch.Generator().manual_seed(9))
    assert batch_goals.shape == (3, 16, 4) and batch_lp.shape == (3, 16)
    serial = torch.Generator().manual_seed(9)
    for b in range(3):
        goals, lp = model.condition(contexts[b]).sample(16, serial)
        torch.testing.assert_close(batch_goals[b], goals, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(batch_lp[b], lp, atol=1e-4, rtol=1e-5)
        with torch.no_grad():
            torch.testing.assert_close(model.log_prob(batch_goals[b], contexts[b]), lp, atol=1e-3, rtol=1e-4)
    assert not torch.allclose(batch_goals[0], batch_goals[1], atol=1e-2)


# ------------------------------------------------------------------- (b) log-det vs autograd
@pytest.mark.parametrize("flow", FLOWS)
def test_log_det_matches_autograd_jacobian(flow: str) -> None:
    model = _random_model(flow, seed=2, double=True)
    x = _goals(4, seed=3).double()
    c = torch.randn(4, 256, dtype=torch.float64)
    _, ladj = model.transform(x, c)
    for i in range(x.shape[0]):
        jac = torch.autograd.functional.jacobian(
            lambda xi, ci=c[i]: model.transform(xi[None], ci[None])[0][0], x[i]
        )
        sign, logabsdet = torch.linalg.slogdet(jac)
        assert sign.item() > 0  # the flow is orientation preserving (monotone transforms)
        assert ladj[i].item() == pytest.approx(logabsdet.item(), abs=1e-8)


# ------------------------------------------------------------------------ (c) normalisation
@pytest.mark.parametrize("flow", FLOWS)
def test_density_integrates_to_one_in_original_units(flow: str) -> None:
    """Riemann sum of p(x | c) over a 2-D grid covering the mass, in original units (std != 1)."""
    model = _random_model(flow, seed=4, dim=2, double=True)
    mean, std = GOAL_MEAN[:2].double(), GOAL_STD[:2].double()
    n = 300
    axes = [
        torch.linspace(float(m - 10 * s), float(m + 10 * s), n, dtype=torch.float64)
        for m, s in zip(mean, std, strict=True)
    ]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    cell = float((axes[0][1] - axes[0][0]) * (axes[1][1] - axes[1][0]))
    for seed in range(2):
        c = torch.randn(256, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        with torch.no_grad():
            mass = float(model.log_prob(grid, c).exp().sum()) * cell
        assert mass == pytest.approx(1.0, abs=0.02)


# --------------------------------------------------------------- (d) fit a conditional toy model
def test_trained_flow_reproduces_conditional_gaussians() -> None:
    """Context selects one of three modes; after a short fit, samples match each mode's mean/std."""
    torch.manual_seed(0)
    modes_mu = torch.tensor([[10.0, -1.5, 4.0, -0.10], [25.0, 0.0, 9.0, 0.00], [18.0, 1.5, 6.0, 0.15]])
    modes_sd = torch.tensor([[2.0, 0.3, 1.0, 0.03], [4.0, 0.5, 1.5, 0.02], [3.0, 0.2, 0.8, 0.05]])
    embeddings = torch.randn(3, 256)

    def batch(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        k = torch.randint(0, 3, (n,))
        goals = modes_mu[k] + modes_sd[k] * torch.randn(n, 4)
        return goals, embeddings[k] + 0.1 * torch.randn(n, 256)

    model = GoalFlow(GoalFlowConfig(hidden_features=(64, 64), context_encoder=(64,)))
    model.fit_normaliser(batch(4096)[0])
    steps = 250
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        goals, ctx = batch(256)
        loss = -model.log_prob(goals, ctx).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    model.eval()
    gen = torch.Generator().manual_seed(1)
    for k in range(3):
        samples, _ = model.sample(embeddings[k], 4000, generator=gen)
        mean_err = (samples.mean(0) - modes_mu[k]) / modes_sd[k]
        std_ratio = samples.std(0) / modes_sd[k]
        assert mean_err.abs().max() < 0.15, (k, mean_err)
        assert ((std_ratio > 0.85) & (std_ratio < 1.15)).all(), (k, std_ratio)
    # the density prefers the context's own mode over the others' means
    with torch.no_grad():
        lp = model.log_prob(modes_mu, embeddings[0])
    assert lp[0] > lp[1] + 5 and lp[0] > lp[2] + 5


# --------------------------------------------------------------- (e) sample log_prob consistency
@pytest.mark.parametrize("flow", FLOWS)
def test_sample_log_prob_equals_log_prob(flow: str) -> None:
    model = _random_model(flow, seed=6)
    c = torch.randn(1, 256)
    goals, lp = model.sample(c, 64, generator=torch.Generator().manual_seed(0))
    assert goals.shape == (64, 4) and lp.shape == (64,)
    assert torch.isfinite(lp).all()
    with torch.no_grad():
        torch.testing.assert_close(lp, model.log_prob(goals, c), atol=1e-4, rtol=1e-5)
    again, _ = model.sample(c, 64, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(again, goals, atol=0, rtol=0)  # reproducible with a generator


@pytest.mark.parametrize("flow", FLOWS)
def test_conditioned_log_prob_equals_the_models_for_one_context_and_a_batch(flow: str) -> None:
    """``condition(c).log_prob`` (no second context encoding, one pass per stage) is
    :meth:`GoalFlow.log_prob`, for goals off the samples too; batched, row ``b`` under context ``b``."""
    model = _random_model(flow, seed=8)
    contexts = torch.randn(3, 256)
    goals = _goals(5, seed=9)
    with torch.no_grad():
        for c in contexts:
            want = model.log_prob(goals, c.expand(len(goals), -1))
            torch.testing.assert_close(model.condition(c).log_prob(goals), want, atol=1e-4, rtol=1e-5)
        batched = model.condition_batch(contexts).log_prob(goals.expand(3, -1, -1))
        assert batched.shape == (3, 5)
        for b, c in enumerate(contexts):
            want = model.log_prob(goals, c.expand(len(goals), -1))
            torch.testing.assert_close(batched[b], want, atol=1e-4, rtol=1e-5)


# ------------------------------------------------------------------ (f) checkpoints and inputs
@pytest.mark.parametrize("flow", FLOWS)
def test_save_load_round_trip(tmp_path, monkeypatch, flow: str) -> None:
    model = _random_model(flow, seed=7).eval()
    x, c = _goals(16, seed=8), torch.randn(16, 256)
    path = tmp_path / "goal_flow.safetensors"
    version = model.save(path)
    assert version == model.model_version and version.startswith(f"goal-flow-{flow}-")

    def no_pickle(*args, **kwargs):
        raise AssertionError("torch.load must not be used")

    monkeypatch.setattr(torch, "load", no_pickle)
    loaded = GoalFlow.load(path)
    assert loaded.config == model.config and loaded.model_version == version
    with torch.no_grad():
        assert torch.equal(loaded.log_prob(x, c), model.log_prob(x, c))
    info = read_checkpoint_info(path)
    assert info["config"]["flow"] == flow and info["weights_dtype"] == "float32"

    half = tmp_path / "half.safetensors"
    half_version = model.save(half, half=True)
    assert half_version != version
    assert half.stat().st_size < 0.7 * path.stat().st_size  # bool masks stay 1 byte
    small = GoalFlow.load(half)
    assert small.normaliser.mean.dtype == torch.float32
    torch.testing.assert_close(small.normaliser.std, model.normaliser.std, atol=0, rtol=0)
    with torch.no_grad():
        torch.testing.assert_close(small.log_prob(x, c), model.log_prob(x, c), atol=0.05, rtol=0.01)


def test_model_version_tracks_weights() -> None:
    a = _random_model("maf", seed=0)
    b = _random_model("maf", seed=0)
    assert a.model_version == b.model_version
    with torch.no_grad():
        b.flow.transform.transforms[0].hyper[0].bias.add_(1e-3)
    assert a.model_version != b.model_version


def test_corrupted_or_foreign_checkpoint_is_rejected(tmp_path) -> None:
    from safetensors.torch import load_file, save_file

    model = _random_model("maf")
    path = tmp_path / "m.safetensors"
    model.save(path)
    meta = read_checkpoint_info(path)
    tensors = load_file(str(path))
    name = "normaliser.mean"
    tensors[name] = tensors[name] + 1.0
    raw_meta = {k: v for k, v in meta.items() if k != "config"}
    raw_meta["config"] = json.dumps(meta["config"])
    save_file(tensors, str(path), metadata=raw_meta)
    with pytest.raises(ValueError, match="content hash"):
        GoalFlow.load(path)
    save_file({"x": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ValueError, match="not a goal-flow checkpoint"):
        GoalFlow.load(tmp_path / "other.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x80\x04not a safetensors file")
    with pytest.raises(ValueError, match="not a readable safetensors"):
        GoalFlow.load(tmp_path / "junk.safetensors")


def test_bad_inputs_raise_clear_value_errors() -> None:
    model = _random_model("maf")
    goals, ctx = _goals(3, seed=0), torch.randn(3, 256)
    with pytest.raises(ValueError, match=r"context must have shape \(B, 256\), got \(3, 128\)"):
        model.log_prob(goals, torch.randn(3, 128))
    with pytest.raises(ValueError, match=r"context must have shape \(256,\), got \(255,\)"):
        model.sample(torch.randn(255), 8)
    with pytest.raises(ValueError, match=r"goals must have shape \(B, 4\)"):
        model.log_prob(torch.zeros(3, 3), ctx)
    with pytest.raises(ValueError, match="batch sizes disagree"):
        model.log_prob(goals, torch.randn(2, 256))
    bad_ctx = torch.randn(256)
    bad_ctx[7] = math.nan
    with pytest.raises(ValueError, match="context contains NaN"):
        model.sample(bad_ctx, 8)
    bad_goals = goals.clone()
    bad_goals[1, 2] = math.inf
    with pytest.raises(ValueError, match="goals contains NaN or infinite"):
        model.log_prob(bad_goals, ctx)
    for k in (0, -1, 10**7):
        with pytest.raises(ValueError, match="num_goals must be in"):
            model.sample(torch.randn(256), k)
    with pytest.raises(ValueError, match="num_goals must be an int"):
        model.sample(torch.randn(256), 2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="must be a numeric array"):
        model.sample("not an embedding", 8)  # type: ignore[arg-type]
    # numpy input and a (1, 256) context are accepted
    g, lp = model.sample(np.zeros((1, 256), dtype=np.float32), 4)
    assert g.shape == (4, 4) and lp.shape == (4,)


def test_config_round_trip_and_validation() -> None:
    cfg = GoalFlowConfig(flow="nsf", hidden_features=[64, 32], context_encoder=[])  # type: ignore[arg-type]
    assert cfg.hidden_features == (64, 32) and cfg.flow_context_dim == 256
    assert GoalFlowConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown GoalFlowConfig keys"):
        GoalFlowConfig.from_dict({"flows": "maf"})
    with pytest.raises(ValueError, match="flow must be one of"):
        GoalFlowConfig(flow="realnvp")
    with pytest.raises(ValueError, match="transforms >= 1"):
        GoalFlowConfig(transforms=0)


def test_normaliser_fit_and_log_det() -> None:
    norm = GoalNormaliser(4, min_std=1e-3)
    goals = _goals(5000, seed=9)
    goals[:, 3] = 0.2  # a constant feature must not give std 0
    norm.fit(goals)
    torch.testing.assert_close(norm.mean[:3], GOAL_MEAN[:3], atol=0.3, rtol=0.05)
    assert norm.std[3].item() == pytest.approx(1e-3)
    torch.testing.assert_close(norm.inverse(norm(goals)), goals, atol=1e-4, rtol=1e-5)
    assert norm.log_abs_det().item() == pytest.approx(-float(norm.std.log().sum()))
    with pytest.raises(ValueError, match="at least 2 goals"):
        norm.fit(goals[:1])
