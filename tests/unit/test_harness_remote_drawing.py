"""The pipeline agent's drawing subscriptions without a bus: a fake session plays the services
(GoalSet on GOALS, Plan-free, a fail-safe Control on CONTROL) and the AgentStep carries the
goals' positions and log-probabilities and the services' fail-safe flag."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from clients.harness.agents import EpisodeContext
from clients.harness.remote import PipelineAgent, route_goals
from services.core.types import NormalisedControl
from services.runtime import codec, topics


class FakeSession:
    """Stores subscriber callbacks by key; ``put`` on OBS answers like the services would."""

    def __init__(self) -> None:
        self.callbacks: dict[str, object] = {}
        self.agent: PipelineAgent | None = None
        self.fail_safe = True

    def declare_subscriber(self, key, callback):
        self.callbacks[key] = callback
        return SimpleNamespace(undeclare=lambda: None)

    def put(self, key, payload, **_options) -> None:
        agent = self.agent
        assert key == topics.OBS.key(agent.vehicle_id)
        obs = self.last_obs
        header = codec.make_header(
            agent.vehicle_id, episode_id=agent._episode_id, sequence=agent._sequence, sim_time_s=0.0
        )
        goals = route_goals(obs.ego, obs.route, obs.target_speed_mps, 2.0)
        msg = codec.encode_goal_set(
            header, goals, obs.route, obs.ego, horizon_s=2.0, model_version="goal-flow-test"
        )
        self.callbacks[topics.GOALS.key(agent.vehicle_id)](SimpleNamespace(payload=msg.SerializeToString()))
        control = codec.encode_control(header, NormalisedControl(0.0, 0.3, 0.0), fail_safe=self.fail_safe)
        self.callbacks[topics.CONTROL.key(agent.vehicle_id)](
            SimpleNamespace(payload=control.SerializeToString())
        )
        self.goals = goals


def test_pipeline_agent_draws_goals_with_log_probs_and_passes_the_service_fail_safe():
    from clients.sim.env import SimEnv

    env = SimEnv("hills", 0, 0, render=True)
    obs = env.reset()
    session = FakeSession()
    agent = PipelineAgent(session, vehicle_id="draw-test", deadline_ms=500.0)
    session.agent, session.last_obs = agent, obs
    assert topics.GOALS.key("draw-test") in session.callbacks
    agent.reset(env, EpisodeContext("hills", 0, 0, "hills__r00__s0000", "draw-test"))
    step = agent.act(obs)
    assert not step.fail_safe and step.service_fail_safe
    np.testing.assert_allclose(step.goals_xy_m, session.goals.cartesian[:, :2])
    np.testing.assert_allclose(step.goal_log_prob, session.goals.log_prob)
    assert step.trajectories_xy_m is None  # no Plan was published
    # the goal flow's version is recorded (a regression: the drawing subscription once shadowed it)
    assert agent.model_versions == {"goal-flow": "goal-flow-test"}
    session.fail_safe = False
    assert not agent.act(obs).service_fail_safe
    # A new episode forgets the last one's goals.
    agent.reset(env, EpisodeContext("hills", 0, 1, "hills__r00__s0001", "draw-test"))
    assert agent._goal_set is None
    agent.close()
