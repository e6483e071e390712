"""Success-rate evaluation of a policy by TorchRL rollouts over several envs at once.

An episode succeeds when any of its steps succeeds (Meta-World's ``info["success"]``, latched by
the env). Episodes run in rounds of ``num_envs``: ``env.rollout(..., break_when_all_done=True)``
steps every env until all are done, freezing those that finished (TorchRL partial steps), so an
env never starts a second episode inside a round and every episode counts once.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

__all__ = ["EvaluationResult", "evaluate_policy"]

_EXPLORATION = {"random": ExplorationType.RANDOM, "deterministic": ExplorationType.DETERMINISTIC}


@dataclass
class EvaluationResult:
    """Outcome of :func:`evaluate_policy`.

    Attributes:
        episodes: episodes run.
        successes: successful episodes.
        success_rate: ``successes / episodes``.
        steps_to_success: env steps to the first success, for each successful episode.
        seconds: wall time of the rollouts.
        episodes_per_second: throughput.
        per_episode: success of each episode, in order (round by round, env by env).

    Examples:
        What :func:`evaluate_policy` returns for 4 episodes of which 3 succeed (the steps are
        those of the successful ones only):

        >>> import json
        >>> result = EvaluationResult(episodes=4, successes=3, success_rate=0.75,
        ...                           steps_to_success=[40, 52, 61],
        ...                           per_episode=[True, False, True, True])
        >>> result.success_rate == sum(result.per_episode) / result.episodes
        True
        >>> json.loads(json.dumps(result.to_dict())) == result.to_dict()  # JSON-ready
        True
    """

    episodes: int
    successes: int
    success_rate: float
    steps_to_success: list[int] = field(default_factory=list)
    seconds: float = 0.0
    episodes_per_second: float = 0.0
    per_episode: list[bool] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain, JSON-serialisable dict."""
        return asdict(self)


def evaluate_policy(
    actor: TensorDictModuleBase,
    env: EnvBase,
    episodes: int,
    *,
    max_steps: int,
    exploration: str = "random",
    seed: int = 0,
    success_key: Any = ("next", "success"),
    progress: bool = False,
) -> EvaluationResult:
    """Runs ``episodes`` episodes of ``actor`` in the batched ``env`` and counts successes.

    Args:
        actor: a TorchRL actor (e.g. :func:`~torchrl_core.pipeline.make_chunk_actor`).
        env: a batched env, ``batch_size = [num_envs]`` (e.g.
            :func:`~torchrl_core.pipeline.make_policy_env`); its own seeds fix the episodes.
        episodes: number of episodes (>= 1); the last round may run more envs than needed, the
            extra episodes are not counted.
        max_steps: step limit of an episode (use the env's ``max_episode_steps``).
        exploration: ``"random"`` (sampled initial noise, as DP3 / MP1 evaluate) or
            ``"deterministic"`` (zero initial noise).
        seed: seeds the actor's noise (the caller's torch RNG is left untouched).
        success_key: the per-step success entry of the rollout.
        progress: show a progress bar.

    Examples:
        >>> from torchrl_core.pipeline import PolicyConfig, build_policy, make_chunk_actor, make_policy_env
        >>> from torchrl_core.modules import ObsActionNormalizer
        >>> from tensordict import TensorDict
        >>> import torch
        >>> cfg = PolicyConfig(obs="state", goal="none", backbone="mp1")
        >>> data = TensorDict(action=torch.rand(10, 4) * 2 - 1, state=torch.randn(10, 18), batch_size=[10])
        >>> policy, _ = build_policy(cfg, ObsActionNormalizer().fit(data, ["action", "state"]))
        >>> env = make_policy_env("reach", cfg, num_envs=2, max_episode_steps=20)
        >>> result = evaluate_policy(make_chunk_actor(policy, 2, 8), env, 3, max_steps=20)
        >>> result.episodes, len(result.per_episode)
        (3, 3)
        >>> env.close()
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}.")
    if exploration not in _EXPLORATION:
        raise ValueError(
            f"unknown exploration {exploration!r}; accepted values: {list(_EXPLORATION)}."
        )
    if len(env.batch_size) != 1:
        raise ValueError(
            f"evaluate_policy needs a batched env with batch_size [num_envs], got "
            f"{tuple(env.batch_size)} (wrap it in a SerialEnv, or use make_policy_env)."
        )
    num_envs = env.batch_size[0]
    rounds = math.ceil(episodes / num_envs)
    per_episode: list[bool] = []
    steps_to_success: list[int] = []
    bar = tqdm(total=episodes, desc="evaluation", unit="episode", disable=not progress)
    start = time.perf_counter()
    was_training = actor.training
    actor.eval()
    with torch.random.fork_rng(), set_exploration_type(_EXPLORATION[exploration]):
        for r in range(rounds):
            torch.manual_seed(seed * 100_003 + r)
            with torch.no_grad():
                rollout = env.rollout(
                    max_steps, actor, break_when_any_done=False, break_when_all_done=True
                )
            success = rollout.get(success_key).reshape(num_envs, rollout.shape[-1])
            for j in range(num_envs):
                if len(per_episode) == episodes:
                    break
                hits = success[j].nonzero()
                per_episode.append(bool(hits.numel()))
                if hits.numel():
                    steps_to_success.append(int(hits[0, 0]) + 1)
                bar.update(1)
    actor.train(was_training)
    bar.close()
    seconds = time.perf_counter() - start
    successes = sum(per_episode)
    return EvaluationResult(
        episodes=episodes,
        successes=successes,
        success_rate=successes / episodes,
        steps_to_success=steps_to_success,
        seconds=round(seconds, 3),
        episodes_per_second=episodes / max(seconds, 1e-9),
        per_episode=per_episode,
    )
