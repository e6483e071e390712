"""Scale-out of evaluation: 1 vs 2 workers, side by side, same episodes, same seeds, same results.

For each observation (state; point cloud, where rendering dominates the env step) the same
untrained MP1-style policy (so every episode runs to its limit and every setting does the same
work) is evaluated on the same episodes by:

- ``1 worker``: a ``SerialEnv`` of 2 envs stepped in this process (backend ``"serial"``);
- ``2 workers``: a ``ParallelEnv`` of the same 2 envs, one worker process each, the policy
  batched here (backend ``"processes"``);
- with ``--ray`` (needs ``pip install ray``): 1 and 2 Ray actors, each with its own 2 envs and
  copy of the policy (backend ``"ray"``), rounds spread over the actors.

The settings alternate (``--repeats`` times) so that machine drift does not pose as a speed-up;
each repeat asserts that every setting returned the serial path's per-episode results. Worker
start-up is timed apart from the rollouts. Run it on a quiet machine and say how loaded it was.

    OMP_NUM_THREADS=1 python benchmarks/bench_eval_scaleout.py           # ~5 minutes on 2 cores
    OMP_NUM_THREADS=1 python benchmarks/bench_eval_scaleout.py --ray     # + Ray, 1 and 2 actors
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import time
from datetime import datetime

import torch
from tensordict import TensorDict

import torchrl_core  # noqa: F401  (MuJoCo's headless GL backend first)
from torchrl_core.modules import ObsActionNormalizer
from torchrl_core.pipeline import make_chunk_actor, make_policy_env
from torchrl_core.pipeline.evaluation import evaluate_policy, evaluate_policy_ray
from torchrl_core.policies import PolicyConfig, build_policy

NUM_ENVS = 2


def make_policy(obs: str, num_points: int):
    cfg = PolicyConfig(
        backbone="mp1",
        goal="none",
        obs=obs,
        num_points=num_points,
        overrides={"down_dims": (32, 64, 128)},
    )
    n = 100
    data = TensorDict(
        action=torch.rand(n, 4) * 2 - 1,
        state=torch.randn(n, 18),
        agent_pos=torch.randn(n, 9),
        batch_size=[n],
    )
    torch.manual_seed(0)
    keys = ["action", "state"] if obs == "state" else ["action", "agent_pos"]
    policy, _ = build_policy(cfg, ObsActionNormalizer().fit(data, keys))
    return cfg, policy.eval()


def run_local(make_env, make_actor, episodes, max_steps, parallel):
    start = time.perf_counter()
    env = make_env(parallel=parallel)
    env.reset()  # process spawn and env construction: start-up, not throughput
    startup = time.perf_counter() - start
    try:
        res = evaluate_policy(make_actor(), env, episodes, max_steps=max_steps, seed=1)
    finally:
        env.close()
    return res, startup


def run_ray(make_env, make_actor, episodes, max_steps, workers):
    start = time.perf_counter()
    res = evaluate_policy_ray(
        make_env, make_actor, episodes, workers=workers, max_steps=max_steps, seed=1
    )
    return res, time.perf_counter() - start - res.seconds


def bench(obs: str, task: str, episodes: int, max_steps: int, repeats: int, ray: bool) -> None:
    cfg, policy = make_policy(obs, 128)
    make_env = functools.partial(
        make_policy_env, task, cfg, num_envs=NUM_ENVS, max_episode_steps=max_steps
    )
    make_actor = functools.partial(make_chunk_actor, policy, cfg.n_obs_steps, cfg.n_action_steps)
    settings = [
        ("1 worker: SerialEnv, this process", "serial", 1),
        ("2 workers: ParallelEnv", "processes", 2),
    ]
    if ray:
        settings += [("1 worker: Ray actor", "ray", 1), ("2 workers: Ray actors", "ray", 2)]
    rates: dict[str, list[float]] = {name: [] for name, _, _ in settings}
    startups: dict[str, list[float]] = {name: [] for name, _, _ in settings}
    print(
        f"\n{obs} observations, {task}: {episodes} episodes of {max_steps} steps, "
        f"{NUM_ENVS} envs per round, {repeats} alternating repeats"
    )
    for rep in range(repeats):
        reference = None
        for name, backend, workers in settings:
            if backend == "ray":
                res, startup = run_ray(make_env, make_actor, episodes, max_steps, workers)
            else:
                res, startup = run_local(
                    make_env, make_actor, episodes, max_steps, backend == "processes"
                )
            outcome = (res.per_episode, res.steps_to_success)
            reference = reference or outcome
            assert outcome == reference, f"{name} gave other results than the serial path"
            assert (res.backend, res.workers) == (backend, workers) and not res.faults
            rates[name].append(res.episodes / res.seconds)
            startups[name].append(startup)
            print(
                f"  repeat {rep}: {name:<36} {res.episodes / res.seconds:6.2f} episodes/s "
                f"(start-up {startup:5.1f} s)",
                flush=True,
            )
    print(f"{'setting':<38}{'episodes/s':>12}{'env steps/s':>13}{'speed-up':>10}{'start-up':>10}")
    base = statistics.median(rates[settings[0][0]])
    for name, _, _ in settings:
        rate = statistics.median(rates[name])
        print(
            f"{name:<38}{rate:>12.2f}{rate * max_steps:>13.0f}{rate / base:>9.2f}x"
            f"{statistics.median(startups[name]):>9.1f}s"
        )
    print("results identical across settings: yes (asserted on every repeat)")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--obs", nargs="+", default=["state", "point_cloud"])
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--ray", action="store_true", help="also time the Ray backend")
    args = parser.parse_args()
    load = os.getloadavg()
    print(
        f"# {datetime.now():%Y-%m-%d %H:%M} {platform.machine()} {os.cpu_count()} CPUs, python "
        f"{platform.python_version()}, torch {torch.__version__}, {torch.get_num_threads()} "
        f"torch threads, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    if args.ray:
        import ray

        ray.init(
            num_cpus=2,
            include_dashboard=False,
            logging_level="WARNING",
            runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}},
        )
    for obs in args.obs:
        bench(obs, args.task, args.episodes, args.max_steps, args.repeats, args.ray)
    load = os.getloadavg()
    print(f"# load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
