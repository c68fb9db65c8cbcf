"""One configured episode, the same for ``hsgon episode``, a benchmark worker and a robot integrator.

``make_environment`` builds the world a ``RunConfig`` names, ``make_agent`` the agent over a built
backend, and ``run_configured_episode`` runs one episode under the run's protocol and failure policy.
"""

from __future__ import annotations

from typing import Any

from hsgon_local.backends import Backend
from hsgon_local.config import EnvironmentConfig, RunConfig
from hsgon_local.errors import UserError
from hsgon_local.evaluation import EpisodeResult, EpisodeSpec, run_episode
from hsgon_local.interfaces import Environment
from hsgon_local.navigation import AgentConfig, HSGONAgent, PerceptionCache
from hsgon_local.protocol import SETTINGS
from hsgon_local.selection import FallbackRanker
from hsgon_local.types import Intrinsics


class ModelRankerFailure(RuntimeError):
    """A model ranker served none of an episode's decisions and the run's policy is ``fail``.

    Not a ``UserError``: the input may be fine and the server down; the CLI exits 1 and names the cause."""


def make_environment(config: EnvironmentConfig) -> Environment:
    intrinsics = Intrinsics(config.width, config.height, config.fov)
    if config.type == "offline":
        from hsgon_local.envs.offline import OfflineEnvironment
        from hsgon_local.scenes import load_scenes

        return OfflineEnvironment(load_scenes(config.scenes), intrinsics)
    if config.type == "ai2thor":
        from hsgon_local.envs.ai2thor import Ai2ThorEnvironment, Ai2ThorOptions

        options = Ai2ThorOptions(platform=config.thor_platform, build=config.thor_build, attach=config.thor_attach,
                                 port=config.thor_port, width=config.width, height=config.height, fov=config.fov,
                                 start_timeout=config.thor_timeout)
        return Ai2ThorEnvironment(options)
    raise UserError(f"--env {config.type!r} is not an environment; use --env offline or --env ai2thor")


def perception_is_deterministic(config: RunConfig) -> bool:
    """Oracle perception without noise gives the same local graph for the same frame: cacheable."""
    parts = (config.detector, config.lvlm, config.segmenter)
    noisy = getattr(config.detector, "miss_rate", 0.0) or getattr(config.lvlm, "wrong_rate", 0.0)
    return all(p.type_name.startswith("oracle") for p in parts) and not noisy


def make_agent(backend: Backend, cache: PerceptionCache | None = None) -> HSGONAgent:
    protocol = backend.config.protocol
    agent_config = AgentConfig(scan_step_deg=protocol.scan_step_deg, arrive_tolerance=protocol.arrive_tolerance)
    return HSGONAgent(backend.perception, backend.ranker, agent_config, cache=cache)


def run_configured_episode(env: Environment, backend: Backend, spec: EpisodeSpec,
                           cache: PerceptionCache | None = None, agent: HSGONAgent | None = None) -> EpisodeResult:
    config = backend.config
    agent = agent or make_agent(backend, cache)
    result = run_episode(env, agent, spec, SETTINGS[config.protocol.setting], max_steps=config.protocol.max_steps,
                         scan_horizon=config.environment.horizon, success_distance=config.protocol.success_distance)
    check_model_served(backend, result)
    return result


def check_model_served(backend: Backend, result: EpisodeResult) -> None:
    ranker: Any = backend.ranker
    if not isinstance(ranker, FallbackRanker) or backend.config.on_model_failure != "fail":
        return
    if ranker.served == 0 and ranker.fell_back > 0:
        raise ModelRankerFailure(
            f"the {backend.config.ranker_label()} ranker answered none of the {ranker.fell_back} decision(s) of episode "
            f"{result.spec.episode_id or result.spec.scene}: {ranker.last_failure}. Fix the model or server, or pass "
            "--on-model-failure fallback to let the semantic score stand in (counted and labelled in the results)"
        )
