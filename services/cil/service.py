"""``dgp serve cil``: the conditional-imitation baseline as a service (``dgp eval --agent cil``).

Subscribes to ``EMBEDDING`` (every vehicle, or ``DGP_CIL_VEHICLE``). For each scene embedding
``m`` with its ego speed and target speed the head (:class:`services.cil.model.CilHead`)
regresses ``[steer, a]`` and the service publishes ``CONTROL`` with the embedding's header
(same vehicle, episode and sequence number, so the harness knows which observation it answers):
``throttle = max(a, 0)``, ``brake = max(-a, 0)``, ``steer``. There is no planner behind it, so
the physical fields ``accel_mps2`` / ``steer_rad`` are 0 and ``fail_safe`` is never set.
``RPC("cil")`` takes a ``SceneEmbedding`` and replies the ``Control`` without publishing.

It is the perception → cil → control path of the CIL row of the results table and it publishes
controls for the vehicle like the mpc does: never run both for the same vehicle. ``dgp up``
therefore does not start it by default; name it (``dgp up --services perception,cil``), as
``dgp eval --agent cil`` does.

Checkpoint: ``DGP_CIL_CHECKPOINT``, else ``models/cil.safetensors`` (written by ``dgp train
cil``). Without one the service refuses to start (exit status 1): an untrained baseline would
only produce meaningless rows. A warning is logged once per perception version when embeddings
come from another perception model than the checkpoint's ``perception_model_version``.

Bad input (undecodable, non-finite values, an embedding whose length is not the head's
``embedding_dim``) becomes an ``Error`` on ``ERROR("cil")``; the service keeps serving.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from google.protobuf.message import Message
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.core.paths import MODELS_DIR
from services.core.types import EgoState, NormalisedControl, Route
from services.runtime import codec
from services.runtime.cli import configure_logging, service_parser, settings_from_args
from services.runtime.errors import DecodeError
from services.runtime.loop import ServiceSpec, run_service
from services.runtime.settings import ServiceSettings, env_prefix
from services.runtime.topics import CONTROL, EMBEDDING, Topic
from services.runtime.version_check import VersionWarner

if TYPE_CHECKING:
    from services.cil.model import CilHead

__all__ = [
    "SERVICE",
    "DEFAULT_CHECKPOINT",
    "CilSettings",
    "CilPolicy",
    "load_policy",
    "warmup_embedding",
    "build_spec",
    "main",
]

SERVICE = "cil"
"""Service name (metrics label, ``ERROR``/``RPC``/``ALIVE`` keys, ``DGP_CIL_`` env prefix)."""
DEFAULT_CHECKPOINT = MODELS_DIR / "cil.safetensors"
"""Where ``dgp train cil`` writes its checkpoint by default."""

log = logging.getLogger("dgp.cil")


class CilSettings(ServiceSettings):
    """Shared service settings plus the cil ones (``DGP_CIL_*``).

    Attributes:
        checkpoint: safetensors checkpoint path; empty = ``models/cil.safetensors``.
        torch_threads: intra-op threads torch may use (1: the other services share the cores).
    """

    model_config = SettingsConfigDict(env_prefix=env_prefix("cil"))  # CilSettings() reads DGP_CIL_*

    checkpoint: str = ""
    torch_threads: int = Field(default=1, ge=1, le=256)


@dataclass
class CilPolicy:
    """A CIL head plus what the service needs around it.

    Attributes:
        head: the model (eval mode).
        model_version: the head's ``model_version`` (logged; the ``Control`` has no version field).
        perception_model_version: the perception whose embeddings the head was trained on
            (checkpoint metadata; empty = unknown). An embedding from another perception model is
            still answered, with a warning logged once per version.
    """

    head: CilHead
    model_version: str
    perception_model_version: str = ""
    _versions: VersionWarner | None = field(default=None, repr=False)

    @property
    def embedding_dim(self) -> int:
        """Length of the embedding the head expects."""
        return int(self.head.config.embedding_dim)

    def act(self, msg: codec.EmbeddingMessage) -> NormalisedControl:
        """The command for one decoded embedding.

        Raises ``DecodeError`` (``CODE_INVALID_ARGUMENT``) if the embedding length is not
        :attr:`embedding_dim`, ``ValueError`` if the head produced a non-finite output.
        """
        values = np.asarray(msg.values, dtype=np.float32).reshape(-1)
        if values.shape[0] != self.embedding_dim:
            raise DecodeError(
                f"SceneEmbedding.values: dim {values.shape[0]}, the cil head expects {self.embedding_dim}"
            )
        self._check_perception_version(msg.model_version)
        import torch

        from services.cil.model import command_from_output

        with torch.inference_mode():
            steer, a = self.head(values, msg.ego.speed_mps, msg.target_speed_mps)[0].tolist()
        if not (np.isfinite(steer) and np.isfinite(a)):
            raise ValueError("the cil head produced a non-finite command")
        return command_from_output(steer, a)

    def _check_perception_version(self, version: str) -> None:
        if self._versions is None:
            self._versions = VersionWarner(self.perception_model_version, "this cil head", log)
        self._versions.check(version)

    def encode(self, msg: codec.EmbeddingMessage, control: NormalisedControl) -> dict[Topic, Message]:
        """The ``CONTROL`` message answering ``msg`` (its header, hence its sequence number)."""
        return {CONTROL: codec.encode_control(codec.answer_header(msg.header), control)}


def load_policy(checkpoint: str | Path | None = None) -> CilPolicy:
    """The policy for ``checkpoint`` (or :data:`DEFAULT_CHECKPOINT`).

    ``ValueError`` if the file does not exist (there is no untrained fallback for a baseline) or
    does not load (not a CIL checkpoint, content hash mismatch).
    """
    from services.cil.model import CilHead, read_checkpoint_info

    path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
    if not path.exists():
        where = (
            "DGP_CIL_CHECKPOINT / --checkpoint"
            if checkpoint
            else "the default path (DGP_CIL_CHECKPOINT unset)"
        )
        raise ValueError(
            f"no cil checkpoint at {path} ({where}); train one with `dgp train cil` "
            "(the baseline has no untrained fallback)"
        )
    info = read_checkpoint_info(path)
    head = CilHead.load(path)
    perception_version = str(info.get("perception_model_version", ""))
    log.info(
        "loaded %s (%s, %s weights, trained on perception %s)",
        path,
        head.model_version,
        info.get("weights_dtype", "?"),
        perception_version or "unknown",
    )
    return CilPolicy(head, head.model_version, perception_version)


def warmup_embedding(dim: int = 256, vehicle: str = "warmup") -> bytes:
    """A valid serialized ``SceneEmbedding``: zeros of length ``dim``, a straight 40 m route along
    +x, ego at the origin at 5 m/s, target speed 8 m/s."""
    route = Route(np.column_stack([np.arange(0.0, 40.0, 2.0), np.zeros(20)]), road_half_width_m=3.5)
    header = codec.make_header(vehicle, episode_id="warmup")
    msg = codec.encode_embedding(
        header, np.zeros(dim, np.float32), route, EgoState(0.0, 0.0, 5.0, 0.0), target_speed_mps=8.0
    )
    return msg.SerializeToString()


def build_spec(policy: CilPolicy) -> ServiceSpec:
    """The cil :class:`~services.runtime.loop.ServiceSpec` (EMBEDDING -> CONTROL, RPC -> Control)."""

    def warmup() -> None:
        # first torch call end to end through the codec, before the token is declared
        msg = codec.decode_embedding(warmup_embedding(policy.embedding_dim))
        for _ in range(2):
            policy.encode(msg, policy.act(msg))

    return ServiceSpec(
        name=SERVICE,
        input=EMBEDDING,
        outputs=(CONTROL,),
        decode=codec.decode_embedding,
        compute=policy.act,
        encode=policy.encode,
        warmup=warmup,
    )


def main(argv: list[str] | None = None) -> int:
    """Run the cil service until SIGINT/SIGTERM; returns the exit status (1: no usable checkpoint)."""
    parser = service_parser(
        SERVICE,
        "The conditional-imitation baseline. Subscribes to dgp/v1/<vehicle>/embedding, regresses the\n"
        "command [steer, throttle - brake] from the embedding and the ego and target speeds, publishes\n"
        "dgp/v1/<vehicle>/control (same sequence number), serves request/reply on dgp/v1/rpc/cil\n"
        "(SceneEmbedding -> Control), reports bad input on dgp/v1/<vehicle>/error/cil and declares\n"
        "dgp/v1/alive/cil/<instance> once warm. It publishes controls like the mpc: never run both\n"
        "for one vehicle (`dgp up` starts it only when named in --services).",
        extra_env=(
            ("CHECKPOINT", "safetensors checkpoint (default models/cil.safetensors; required)"),
            ("TORCH_THREADS", "torch intra-op threads (default 1)"),
        ),
    )
    parser.add_argument("--checkpoint", help="cil checkpoint (.safetensors)")
    settings = settings_from_args(SERVICE, CilSettings, parser.parse_args(argv))
    if settings is None:
        return 2
    configure_logging(settings)
    import torch

    torch.set_num_threads(settings.torch_threads)
    try:
        policy = load_policy(settings.checkpoint or None)
    except ValueError as exc:
        log.error("cil: cannot start: %s", exc)
        return 1
    log.info(
        "cil starting: connect %s, vehicle %r, instance %r, model %s (perception %s), torch threads %d",
        ",".join(settings.zenoh_connect),
        settings.vehicle,
        settings.instance_id,
        policy.model_version,
        policy.perception_model_version or "unknown",
        settings.torch_threads,
    )
    return run_service(build_spec(policy), settings)


if __name__ == "__main__":
    sys.exit(main())
