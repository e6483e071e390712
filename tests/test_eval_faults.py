"""Evaluation under env faults and across backends (``pipeline.evaluation``).

Faults are real: a sub-env that raises inside its step, a ParallelEnv worker process that is
killed with SIGKILL, a Ray actor whose process exits. The reference is the fault-free serial run:
a survived fault must leave the result identical to it, a fault that persists must be recorded
(episodes counted as unsuccessful, listed with the reason), never dropped from the denominator.

The actor is Meta-World's scripted reach policy plus Gaussian noise drawn from torch's RNG, so
that episodes both succeed and fail and the per-round noise seeding is exercised.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import signal
from pathlib import Path

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import ParallelEnv, SerialEnv, Transform

from torchrl_core.envs import make_metaworld_env
from torchrl_core.pipeline.evaluation import (
    EVAL_BACKENDS,
    check_eval_backend,
    evaluate_policy,
    evaluate_policy_ray,
    evaluate_with_backend,
)

EPISODES, NUM_ENVS, MAX_STEPS, SIGMA = 6, 2, 60, 0.5
HAS_RAY = importlib.util.find_spec("ray") is not None


class NoisyReachExpert(TensorDictModuleBase):
    """Meta-World's scripted reach policy + N(0, sigma^2) noise from torch's global RNG."""

    def __init__(self, sigma: float = SIGMA) -> None:
        super().__init__()
        from metaworld.policies import ENV_POLICY_MAP

        self.expert = ENV_POLICY_MAP["reach-v3"]()
        self.sigma = sigma
        self.in_keys, self.out_keys = ["full_state"], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("full_state").reshape(-1, 39).numpy()
        expert = torch.stack([torch.as_tensor(self.expert.get_action(o)) for o in obs]).float()
        noise = self.sigma * torch.randn(expert.shape)
        action = (expert + noise).clamp(-1, 1).reshape(*tensordict.batch_size, 4)
        return tensordict.set("action", action)


class Fault(Transform):
    """Injects a fault at step ``step`` of the ``episode``-th episode of this env instance.

    ``kind="raise"`` raises a RuntimeError; ``kind="kill"`` SIGKILLs the process the env runs in
    (a ParallelEnv worker, a Ray actor). With ``once`` (a marker file path), only the first env
    instance to get there faults (a transient fault); without, every rebuilt env does (a
    persistent one).
    """

    def __init__(self, episode: int, step: int, kind: str = "raise", once: str | None = None):
        super().__init__()
        self.episode, self.step, self.kind, self.once = episode, step, kind, once
        self.resets, self.steps = 0, 0

    def _reset(self, tensordict, tensordict_reset):
        self.resets += 1  # resets - 1: index of the current episode of this env instance
        self.steps = 0
        return tensordict_reset

    def _step(self, tensordict, next_tensordict):
        self.steps += 1
        if self.resets - 1 == self.episode and self.steps == self.step:
            if self.once is not None:
                if os.path.exists(self.once):
                    return next_tensordict
                Path(self.once).touch()
            if self.kind == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError(f"injected fault at step {self.step} of episode {self.episode}")
        return next_tensordict


def make_sub_env(seed: int, fault: dict | None = None):
    env = make_metaworld_env(
        "reach",
        obs=("full_state",),
        seed=seed,
        max_episode_steps=MAX_STEPS,
        terminate_on_success=True,
    )
    if fault is not None:
        env.append_transform(Fault(**fault))
    return env


def make_env(parallel: bool = False, faults: dict[int, dict] | None = None, num_envs=NUM_ENVS):
    factories = [
        functools.partial(make_sub_env, 1000 + j, (faults or {}).get(j)) for j in range(num_envs)
    ]
    return (ParallelEnv if parallel else SerialEnv)(num_envs, factories)


def run(env, episodes=EPISODES, **kwargs):
    try:
        return evaluate_policy(
            NoisyReachExpert(), env, episodes, max_steps=MAX_STEPS, seed=7, **kwargs
        )
    finally:
        if not env.is_closed:
            env.close()


def same_episodes(a, b) -> bool:
    return (a.per_episode, a.steps_to_success) == (b.per_episode, b.steps_to_success)


@pytest.fixture(scope="module")
def reference():
    """The fault-free serial evaluation that every other run must reproduce."""
    result = run(make_env())
    assert 0 < result.successes < EPISODES, "the test actor must both succeed and fail"
    assert result.faults == [] and result.errors == []
    assert (result.backend, result.workers) == ("serial", 1)
    return result


def test_reference_is_reproducible_through_the_backend_switch(reference):
    again = evaluate_with_backend(
        make_env, NoisyReachExpert, EPISODES, backend="serial", max_steps=MAX_STEPS, seed=7
    )
    assert same_episodes(again, reference)


def test_parallel_backend_gives_the_serial_result(reference):
    result = run(make_env(parallel=True))
    assert (result.backend, result.workers) == ("processes", NUM_ENVS)
    assert same_episodes(result, reference)
    assert result.faults == []


def test_env_that_raises_is_restarted_and_its_round_rerun(reference, tmp_path):
    # env 1 raises at step 5 of its second episode (round 1), once
    fault = {"episode": 1, "step": 5, "once": str(tmp_path / "fired")}
    result = run(make_env(faults={1: fault}))
    assert (tmp_path / "fired").exists()
    assert same_episodes(result, reference)  # replayed to round 1: same initial states and noise
    assert result.errors == []
    assert [(f["round"], f["attempt"], f["outcome"]) for f in result.faults] == [(1, 1, "retried")]
    assert "injected fault at step 5" in result.faults[0]["reason"]


def test_persistent_fault_is_recorded_with_its_reason_and_kept_in_the_denominator(
    reference, caplog
):
    # every rebuilt env 0 raises in round 2: retried, then recorded
    with caplog.at_level("WARNING"):
        result = run(make_env(faults={0: {"episode": 2, "step": 3}}), max_retries=1)
    assert result.episodes == EPISODES == len(result.per_episode)
    assert [e["episode"] for e in result.errors] == [4, 5]  # round 2 = episodes 4 and 5
    assert all("injected fault at step 3" in e["reason"] for e in result.errors)
    assert [(f["attempt"], f["outcome"]) for f in result.faults] == [
        (1, "retried"),
        (2, "recorded"),
    ]
    assert result.per_episode[:4] == reference.per_episode[:4]  # the other rounds are untouched
    assert result.per_episode[4:] == [False, False]
    assert result.success_rate == sum(reference.per_episode[:4]) / EPISODES
    assert "recorded as failed" in caplog.text


def test_killed_parallel_worker_is_restarted_and_its_round_rerun(reference, tmp_path):
    # the ParallelEnv worker of env 0 SIGKILLs itself at step 4 of round 1, once
    fault = {"episode": 1, "step": 4, "kind": "kill", "once": str(tmp_path / "killed")}
    result = run(make_env(parallel=True, faults={0: fault}))
    assert (tmp_path / "killed").exists()
    assert same_episodes(result, reference)
    assert result.errors == []
    assert [(f["round"], f["outcome"]) for f in result.faults] == [(1, "retried")]
    assert "worker 0 dead" in result.faults[0]["reason"]


def test_policy_errors_are_not_env_faults():
    class Broken(NoisyReachExpert):
        def forward(self, tensordict):
            raise ValueError("a bug in the policy")

    env = make_env()
    try:
        with pytest.raises(ValueError, match="a bug in the policy"):
            evaluate_policy(Broken(), env, 2, max_steps=MAX_STEPS)
    finally:
        env.close()


def test_every_round_failing_raises():
    env = make_env(faults={1: {"episode": 0, "step": 2}})
    with pytest.raises(RuntimeError, match="every round failed.*injected fault"):
        run(env, episodes=2, max_retries=0)


def test_backend_switch_is_validated():
    assert EVAL_BACKENDS == ("serial", "processes", "ray")
    assert check_eval_backend("serial", None, 4) == 1
    assert check_eval_backend("processes", 4, 4) == 4
    with pytest.raises(ValueError, match="accepted values"):
        check_eval_backend("dask", None, 4)
    with pytest.raises(ValueError, match="workers=1"):
        check_eval_backend("serial", 2, 4)
    with pytest.raises(ValueError, match="one worker process per env"):
        check_eval_backend("processes", 2, 4)
    with pytest.raises(ValueError, match="max_retries"):
        run(make_env(), max_retries=-1)


def test_ray_backend_without_ray_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "ray", None)  # as if not installed
    with pytest.raises(ImportError, match="pip install ray"):
        evaluate_with_backend(make_env, NoisyReachExpert, 2, backend="ray", max_steps=MAX_STEPS)


@pytest.mark.skipif(not HAS_RAY, reason="Ray is an optional dependency (pip install ray)")
@pytest.mark.slow
def test_ray_backend_one_and_two_workers_give_the_serial_result(reference, tmp_path):
    import ray

    # the workers unpickle this module's env and actor factories
    path = os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        logging_level="WARNING",
        runtime_env={"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}},
    )
    try:
        for workers in (1, 2):
            result = evaluate_policy_ray(
                make_env, NoisyReachExpert, EPISODES, workers=workers, max_steps=MAX_STEPS, seed=7
            )
            assert (result.backend, result.workers) == ("ray", workers)
            assert same_episodes(result, reference)
        # a Ray actor whose process is killed in round 1: replaced, the round re-run
        fault = {"episode": 1, "step": 4, "kind": "kill", "once": str(tmp_path / "killed")}
        faulty = functools.partial(make_env, faults={0: fault})
        result = evaluate_policy_ray(
            faulty, NoisyReachExpert, EPISODES, workers=2, max_steps=MAX_STEPS, seed=7
        )
        assert (tmp_path / "killed").exists()
        assert same_episodes(result, reference)
        assert [f["outcome"] for f in result.faults] == ["retried"]
        assert "Ray actor died" in result.faults[0]["reason"]
    finally:
        ray.shutdown()


def test_policy_bundle_backends_and_study_key():
    from tensordict import TensorDict

    from torchrl_core.modules import ObsActionNormalizer
    from torchrl_core.pipeline import PolicyBundle, StudyConfig
    from torchrl_core.policies import PolicyConfig, build_policy

    cfg = PolicyConfig(obs="state", goal="none", backbone="mp1")
    data = TensorDict(action=torch.rand(10, 4) * 2 - 1, state=torch.randn(10, 18), batch_size=[10])
    policy, _ = build_policy(cfg, ObsActionNormalizer().fit(data, ["action", "state"]))
    bundle = PolicyBundle(policy.eval(), cfg, ["reach-v3"], None, None, None, {})
    kwargs = {"num_envs": 1, "max_steps": 16, "noise_seed": 3}
    serial = bundle.evaluate("reach", 2, **kwargs)
    parallel = bundle.evaluate("reach", 2, backend="processes", **kwargs)
    assert (serial.backend, parallel.backend, parallel.workers) == ("serial", "processes", 1)
    assert same_episodes(serial, parallel) and serial.episodes == 2
    with pytest.raises(ValueError, match="accepted values"):
        bundle.evaluate("reach", 4, backend="threads", **kwargs)
    # the study's switch: one key, checked when the config is built
    study = StudyConfig(name="s", tasks=["reach"], methods=["mp1"], final_backend="processes")
    assert (study.final_backend, study.final_workers) == ("processes", None)
    with pytest.raises(ValueError, match="one worker process per env"):
        StudyConfig(
            name="s", tasks=["reach"], methods=["mp1"], final_backend="processes", final_workers=3
        )
