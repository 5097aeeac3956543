"""``dgp serve goal-flow``: the conditional goal flow as a service (docs/design.md §1.2).

Subscribes to ``EMBEDDING`` (every vehicle, or ``DGP_GOAL_FLOW_VEHICLE``). For each scene
embedding ``m`` it conditions the flow once (:meth:`GoalFlow.condition`), draws ``K`` Frenet
goals ``[s_m, d_m, speed_mps, dyaw_rad]`` with their log-densities, converts them to world
states ``[x_m, y_m, speed_mps, yaw_rad]`` on the message's own route
(``CubicSplinePath(route.waypoints_xy_m)`` + :func:`~services.core.frenet.frenet_to_states`) and
publishes ``GOALS`` with the embedding's sequence number, route and ego state, the flow's
``model_version`` and ``horizon_s = horizon_steps * 0.05 s``. ``RPC("goal-flow")`` takes a
``SceneEmbedding`` and replies the ``GoalSet`` without publishing.

Route proposals. Beside the ``K`` samples the service adds a few goals along the route
(:func:`services.core.route_goals.route_goals` at the embedding's ``target_speed_mps``: speed
factors 1, 0.5 and 0, i.e. "go on at the target speed", "slow down", "stop within the horizon"),
each with its log-density **under the flow** for this embedding. Sampling alone can miss a mode
the planner needs once obstacles are taken into account (after a stop the samples collapse onto
"stay stopped"); scored by the flow they compete with the samples on the same footing. They are
the last ``R`` goals of the set; ``DGP_GOAL_FLOW_ROUTE_PROPOSALS=0`` turns them off, and they are
skipped when the embedding carries no target speed.

Occupancy. The embedding's predicted occupancy grid (if any) is forwarded unchanged in the
``GoalSet`` for the mpc's clearance check.

Checkpoint: ``DGP_GOAL_FLOW_CHECKPOINT``, else ``models/goal_flow.safetensors`` if it exists,
else an **untrained** (randomly initialised) flow, announced by a loud warning and
``model_version = "untrained"``. ``horizon_steps`` comes from the checkpoint metadata key
``horizon_steps`` (written by ``dgp train goal-flow``), default 40.

Bad input (undecodable, non-finite values, an embedding whose length is not the model's
``context_dim``) becomes an ``Error`` on ``ERROR("goal-flow")``; the service keeps serving.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from google.protobuf.message import Message
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.core.constants import STEP_S
from services.core.paths import MODELS_DIR
from services.core.types import EgoState, GoalSet, Route
from services.runtime import codec
from services.runtime.cli import configure_logging, service_parser, settings_from_args
from services.runtime.errors import DecodeError
from services.runtime.loop import ServiceSpec, run_service
from services.runtime.settings import ServiceSettings, env_prefix
from services.runtime.topics import EMBEDDING, GOALS, Topic
from services.runtime.version_check import VersionWarner

if TYPE_CHECKING:
    import torch

    from services.goal_flow.model import GoalFlow

__all__ = [
    "SERVICE",
    "DT_S",
    "DEFAULT_HORIZON_STEPS",
    "DEFAULT_CHECKPOINT",
    "UNTRAINED_VERSION",
    "GoalFlowSettings",
    "GoalSampler",
    "load_sampler",
    "warmup_embedding",
    "build_spec",
    "main",
]

SERVICE = "goal-flow"
"""Service name (metrics label, ``ERROR``/``RPC``/``ALIVE`` keys, ``DGP_GOAL_FLOW_`` env prefix)."""
DT_S = STEP_S
"""Simulator step [s] (:data:`services.core.constants.STEP_S`); a goal ``horizon_steps`` ahead lies ``horizon_steps * DT_S`` seconds ahead."""
DEFAULT_HORIZON_STEPS = 40
"""Horizon [steps] assumed when the checkpoint does not say (2 s at 20 Hz)."""
DEFAULT_CHECKPOINT = MODELS_DIR / "goal_flow.safetensors"
"""Where ``dgp train goal-flow`` writes its checkpoint by default."""
UNTRAINED_VERSION = "untrained"
"""``model_version`` reported when no checkpoint was found."""

log = logging.getLogger("dgp.goal_flow")


class GoalFlowSettings(ServiceSettings):
    """Shared service settings plus the goal-flow ones (``DGP_GOAL_FLOW_*``).

    Attributes:
        num_goals: goals ``K`` sampled per embedding.
        checkpoint: safetensors checkpoint path; empty = ``models/goal_flow.safetensors`` if present.
        torch_threads: intra-op threads torch may use (1: the other services share the cores).
        seed: seed of the sampling generator; ``None`` = nondeterministic.
        route_proposals: add the route proposals (module docstring).
        max_batch: most vehicles sampled in one pass of the flow (1: one at a time).
    """

    model_config = SettingsConfigDict(
        env_prefix=env_prefix("goal-flow")
    )  # GoalFlowSettings() reads DGP_GOAL_FLOW_*

    num_goals: int = Field(default=64, ge=1, le=codec.MAX_GOALS - 8)
    route_proposals: bool = True
    checkpoint: str = ""
    torch_threads: int = Field(default=1, ge=1, le=256)
    seed: int | None = None
    max_batch: int = Field(default=8, ge=1, le=256)


@dataclass
class GoalSampler:
    """A goal flow plus what the service needs around it.

    Attributes:
        flow: the model (eval mode).
        model_version: reported in every ``GoalSet`` (``"untrained"`` without a checkpoint).
        horizon_steps: steps between the embedding's time and the goal's.
        num_goals: ``K``.
        generator: torch generator used for sampling (``None``: torch's global one).
        perception_model_version: the perception model whose embeddings the flow was trained on
            (checkpoint metadata; empty = unknown). An embedding from another perception model is
            still answered, with a warning logged once per version: its goals do not mean much.
        route_speed_factors: speed factors of the route proposals (empty: none).
    """

    flow: GoalFlow
    model_version: str
    horizon_steps: int = DEFAULT_HORIZON_STEPS
    num_goals: int = 64
    generator: torch.Generator | None = None
    perception_model_version: str = ""
    route_speed_factors: tuple[float, ...] = (1.0, 0.5, 0.0)
    _versions: VersionWarner | None = field(default=None, repr=False)

    @property
    def horizon_s(self) -> float:
        """Goal horizon [s] = ``horizon_steps * DT_S``."""
        return self.horizon_steps * DT_S

    @property
    def context_dim(self) -> int:
        """Length of the embedding the flow expects."""
        return int(self.flow.config.context_dim)

    def sample_goals(self, msg: codec.EmbeddingMessage) -> GoalSet:
        """``K`` goals for one decoded embedding: Frenet samples, their world states, log-densities.

        Raises ``DecodeError`` (``CODE_INVALID_ARGUMENT``) if the embedding length is not
        :attr:`context_dim`, ``ValueError`` if the route cannot carry a spline or the flow
        produced non-finite goals.
        """
        conditioned = self.flow.condition(self._values(msg))
        goals, log_prob = conditioned.sample(self.num_goals, self.generator)
        return self._goal_set(msg, conditioned.log_prob, goals.double().numpy(), log_prob.double().numpy())

    def sample_goals_batch(self, msgs: Sequence[codec.EmbeddingMessage]) -> list[GoalSet]:
        """:meth:`sample_goals` of several vehicles' embeddings with one conditioning and one
        sampling pass of the flow (``(B, K)`` goals); with the service's generator the draws are
        those the vehicles would get one after another in this order. Any bad input raises (the
        service loop then computes each alone)."""
        if len(msgs) == 1:
            return [self.sample_goals(msgs[0])]
        values = [self._values(msg) for msg in msgs]
        goals, log_prob = self.flow.condition_batch(np.stack(values)).sample(self.num_goals, self.generator)
        frenet, lp = goals.double().numpy(), log_prob.double().numpy()
        return [
            self._goal_set(msg, self.flow.condition(v).log_prob, frenet[b], lp[b])
            for b, (msg, v) in enumerate(zip(msgs, values, strict=True))
        ]

    def _values(self, msg: codec.EmbeddingMessage) -> np.ndarray:
        """The embedding ``(context_dim,)`` float32 (``DecodeError`` for another length)."""
        values = np.asarray(msg.values, dtype=np.float32).reshape(-1)
        if values.shape[0] != self.context_dim:
            raise DecodeError(
                f"SceneEmbedding.values: dim {values.shape[0]}, the goal-flow model expects {self.context_dim}"
            )
        self._check_perception_version(msg.model_version)
        return values

    def _goal_set(
        self,
        msg: codec.EmbeddingMessage,
        log_prob: Callable[[np.ndarray], Any],
        frenet: np.ndarray,
        lp: np.ndarray,
    ) -> GoalSet:
        """The samples plus the route proposals, as world states on the message's route;
        ``log_prob`` maps Frenet goals ``(R, 4)`` to their log-density under the message's
        conditioned flow (:meth:`services.goal_flow.model.ConditionedGoalFlow.log_prob`)."""
        from services.core.frenet import frenet_to_states
        from services.core.route_goals import route_goals
        from services.core.spline import CubicSplinePath

        try:
            path = CubicSplinePath(msg.route.waypoints_xy_m)
        except ValueError as exc:
            raise DecodeError(f"SceneEmbedding.route: {exc}") from exc
        if self.route_speed_factors and msg.target_speed_mps > 0.0:
            proposals = route_goals(
                msg.ego,
                msg.route,
                msg.target_speed_mps,
                self.horizon_s,
                lateral_offsets_m=(0.0,),
                speed_factors=self.route_speed_factors,
                path=path,
            ).frenet
            frenet = np.concatenate([frenet, proposals])
            lp = np.concatenate([lp, log_prob(proposals).double().numpy()])
        if not (np.all(np.isfinite(frenet)) and np.all(np.isfinite(lp))):
            raise ValueError("the goal flow produced non-finite goals or log-densities")
        return GoalSet(frenet=frenet, cartesian=frenet_to_states(path, frenet), log_prob=lp)

    def _check_perception_version(self, version: str) -> None:
        if self._versions is None:
            self._versions = VersionWarner(self.perception_model_version, "this goal flow", log)
        self._versions.check(version)

    def encode(self, msg: codec.EmbeddingMessage, goals: GoalSet) -> dict[Topic, Message]:
        """The ``GOALS`` message answering ``msg``."""
        return {
            GOALS: codec.encode_goal_set(
                msg.header,
                goals,
                msg.route,
                msg.ego,
                model_version=self.model_version,
                horizon_s=self.horizon_s,
                occupancy=msg.occupancy_msg,
            )
        }


def load_sampler(
    checkpoint: str | Path | None = None,
    *,
    num_goals: int = 64,
    seed: int | None = None,
    route_proposals: bool = True,
) -> GoalSampler:
    """The sampler for ``checkpoint`` (or the default one, or an untrained flow with a warning).

    An explicitly named checkpoint that does not exist or does not load raises ``ValueError``;
    only the *default* path may be absent.
    """
    import torch

    from services.goal_flow.model import GoalFlow, GoalFlowConfig, read_checkpoint_info

    generator = torch.Generator().manual_seed(seed) if seed is not None else None
    path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
    if not path.exists():
        if checkpoint:
            raise ValueError(f"goal-flow checkpoint {path} does not exist")
        log.warning(
            "!!! NO GOAL-FLOW CHECKPOINT (%s absent, DGP_GOAL_FLOW_CHECKPOINT unset): serving an UNTRAINED, "
            "randomly initialised flow; its goals are meaningless. Train one with `dgp train goal-flow`. !!!",
            path,
        )
        flow = GoalFlow(GoalFlowConfig()).eval()
        return GoalSampler(
            flow,
            UNTRAINED_VERSION,
            DEFAULT_HORIZON_STEPS,
            num_goals,
            generator,
            route_speed_factors=(1.0, 0.5, 0.0) if route_proposals else (),
        )
    info = read_checkpoint_info(path)
    flow = GoalFlow.load(path)
    try:
        horizon = int(info.get("horizon_steps", DEFAULT_HORIZON_STEPS))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad horizon_steps metadata {info.get('horizon_steps')!r}") from exc
    if horizon < 1:
        raise ValueError(f"{path}: horizon_steps must be >= 1, got {horizon}")
    if "dt_s" in info:  # the step its horizon counts in must be the stack's
        try:
            trained_dt_s = float(info["dt_s"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: bad dt_s metadata {info['dt_s']!r}") from exc
        if abs(trained_dt_s - DT_S) > 1e-9:
            raise ValueError(
                f"{path}: trained on steps of {trained_dt_s} s, but the stack steps {DT_S} s: its "
                f"{horizon}-step goals would lie at the wrong time"
            )
    if info.get("context") == "state":
        log.warning(
            "%s was trained on the stand-in *state* context (--context state), not on perception "
            "embeddings; its goals do not follow the SceneEmbedding it is given",
            path,
        )
    perception_version = str(info.get("perception_model_version", ""))
    log.info(
        "loaded %s (%s, horizon %d steps, trained on perception %s)",
        path,
        flow.model_version,
        horizon,
        perception_version or "unknown",
    )
    return GoalSampler(
        flow,
        flow.model_version,
        horizon,
        num_goals,
        generator,
        perception_version,
        route_speed_factors=(1.0, 0.5, 0.0) if route_proposals else (),
    )


def warmup_embedding(dim: int = 256, vehicle: str = "warmup") -> bytes:
    """A valid serialized ``SceneEmbedding``: zeros of length ``dim``, a straight 40 m route along
    +x, ego at the origin at 5 m/s."""
    route = Route(np.column_stack([np.arange(0.0, 40.0, 2.0), np.zeros(20)]), road_half_width_m=3.5)
    header = codec.make_header(vehicle, episode_id="warmup")
    msg = codec.encode_embedding(
        header, np.zeros(dim, np.float32), route, EgoState(0.0, 0.0, 5.0, 0.0), target_speed_mps=8.0
    )
    return msg.SerializeToString()


def build_spec(sampler: GoalSampler, max_batch: int = 8) -> ServiceSpec:
    """The goal-flow :class:`~services.runtime.loop.ServiceSpec` (EMBEDDING -> GOALS, RPC -> GoalSet)."""

    def warmup() -> None:
        # First torch call, spline fit and projection kernels, end to end through the codec.
        msg = codec.decode_embedding(warmup_embedding(sampler.context_dim))
        for _ in range(2):
            sampler.encode(msg, sampler.sample_goals(msg))
        if max_batch > 1:
            sampler.sample_goals_batch([msg, msg])

    return ServiceSpec(
        name=SERVICE,
        input=EMBEDDING,
        outputs=(GOALS,),
        decode=codec.decode_embedding,
        compute=sampler.sample_goals,
        encode=sampler.encode,
        warmup=warmup,
        compute_batch=sampler.sample_goals_batch if max_batch > 1 else None,
        max_batch=max_batch,
    )


def main(argv: list[str] | None = None) -> int:
    """Run the goal-flow service until SIGINT/SIGTERM; returns the exit status."""
    parser = service_parser(
        SERVICE,
        "The goal-prediction service. Subscribes to dgp/v1/<vehicle>/embedding, samples K Frenet\n"
        "goals from the conditional flow, converts them to world states on the message's route,\n"
        "publishes dgp/v1/<vehicle>/goals (same sequence number), serves request/reply on\n"
        "dgp/v1/rpc/goal-flow (SceneEmbedding -> GoalSet), reports bad input on\n"
        "dgp/v1/<vehicle>/error/goal-flow and declares dgp/v1/alive/goal-flow/<instance> once warm.",
        extra_env=(
            (
                "CHECKPOINT",
                "safetensors checkpoint (default models/goal_flow.safetensors if present, else UNTRAINED)",
            ),
            ("NUM_GOALS", "goals K per embedding (default 64)"),
            ("TORCH_THREADS", "torch intra-op threads (default 1)"),
            ("SEED", "sampling seed (default: nondeterministic)"),
            ("ROUTE_PROPOSALS", "1 | 0: add route proposals scored by the flow (default 1)"),
            ("MAX_BATCH", "most vehicles sampled in one pass of the flow (default 8; 1 = one at a time)"),
        ),
    )
    parser.add_argument("--checkpoint", help="goal-flow checkpoint (.safetensors)")
    parser.add_argument("--num-goals", dest="num_goals", type=int, help="goals K per embedding")
    settings = settings_from_args(SERVICE, GoalFlowSettings, parser.parse_args(argv))
    if settings is None:
        return 2
    configure_logging(settings)
    import torch

    torch.set_num_threads(settings.torch_threads)
    try:
        sampler = load_sampler(
            settings.checkpoint or None,
            num_goals=settings.num_goals,
            seed=settings.seed,
            route_proposals=settings.route_proposals,
        )
    except ValueError as exc:
        log.error("goal-flow: cannot load the model: %s", exc)
        return 1
    log.info(
        "goal-flow starting: connect %s, vehicle %r, instance %r, model %s, K=%d, horizon %.2f s, "
        "torch threads %d",
        ",".join(settings.zenoh_connect),
        settings.vehicle,
        settings.instance_id,
        sampler.model_version,
        sampler.num_goals,
        sampler.horizon_s,
        settings.torch_threads,
    )
    return run_service(build_spec(sampler, settings.max_batch), settings)


if __name__ == "__main__":
    sys.exit(main())
