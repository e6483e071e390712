"""Environment-stepping and demo-generation speed.

For each task, steps ``make_metaworld_env`` driven by the scripted expert (observations included,
one process, one torch thread) in state mode and in point-cloud mode with each farthest point
sampling backend, side by side in one run; then times the generation of a demo dataset.

    python benchmarks/bench_envs.py                       # all of it (a few minutes)
    python benchmarks/bench_envs.py --skip-generation --steps 200
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time
from datetime import date
from pathlib import Path

import torch

import torchrl_core  # noqa: F401  (chooses the MuJoCo GL backend first)
from torchrl_core.data import (
    DemoSpec,
    ObservationConfig,
    ScriptedDemonstrator,
    generate_demo_dataset,
)
from torchrl_core.envs import make_metaworld_env


def step_rate(task: str, steps: int, **env_kwargs) -> float:
    """Expert-driven env steps per second, observations included (resets excluded)."""
    obs = tuple(dict.fromkeys((*env_kwargs.pop("obs"), "full_state")))
    env = make_metaworld_env(task, obs=obs, seed=0, max_episode_steps=500, **env_kwargs)
    expert = ScriptedDemonstrator(task)
    td = env.reset()
    env.rollout(5, expert, auto_reset=False, tensordict=td)  # warm-up: GL context, caches
    done_steps, elapsed = 0, 0.0
    while done_steps < steps:
        td = env.reset()
        start = time.perf_counter()
        traj = env.rollout(min(150, steps - done_steps), expert, auto_reset=False, tensordict=td)
        elapsed += time.perf_counter() - start
        done_steps += traj.shape[0]
    env.close()
    return done_steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=["reach", "drawer-open", "pick-place"])
    parser.add_argument("--steps", type=int, default=300, help="timed steps per configuration")
    parser.add_argument("--generation-task", default="drawer-open")
    parser.add_argument("--generation-episodes", type=int, default=60)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip-generation", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)

    print(
        f"# {date.today()}  {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread, "
        f"python {platform.python_version()}, torch {torch.__version__}"
    )
    pc = dict(obs=("point_cloud", "agent_pos"), num_points=512, image_size=128, camera="corner4")
    configs = {
        "state": dict(obs=("state", "agent_pos")),
        "point_cloud fpsample": dict(pc, fps_backend="fpsample"),
        "point_cloud numpy FPS": dict(pc, fps_backend="numpy"),
        "point_cloud torch FPS": dict(pc, fps_backend="torch"),
        "point_cloud fpsample, robot removed": dict(pc, fps_backend="fpsample", remove_robot=True),
    }
    print(
        f"\nExpert-driven steps/s with observations ({args.steps} steps, 1 process, 128x128 depth, 512 points)"
    )
    header = f"{'task':<16}" + "".join(f"{name:>38}" for name in configs)
    print(header)
    for task in args.tasks:
        rates = {name: step_rate(task, args.steps, **dict(kw)) for name, kw in configs.items()}
        base = rates["point_cloud fpsample"]
        cells = []
        for name, rate in rates.items():
            ratio = f" ({rate / base:.2f}x)" if name.startswith("point_cloud") else ""
            cells.append(f"{rate:>8.1f}{ratio}")
        print(f"{task:<16}" + "".join(f"{c:>38}" for c in cells))

    if args.skip_generation:
        return
    spec = DemoSpec(
        args.generation_task,
        "action_free",
        args.generation_episodes,
        observation=ObservationConfig(
            obs=("point_cloud", "agent_pos", "state"), num_points=512, image_size=128
        ),
    )
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        path = generate_demo_dataset(spec, Path(tmp) / "ds", workers=args.workers, progress=False)
        wall = time.perf_counter() - start
        from torchrl_core.data import DemoDataset

        steps = len(DemoDataset(path))
    print(
        f"\nGeneration: {args.generation_episodes} point-cloud episodes of {spec.task} on {args.workers} "
        f"workers: {wall:.1f} s wall ({steps} steps, {steps / wall:.0f} steps/s, process start-up included)"
    )


if __name__ == "__main__":
    main()
