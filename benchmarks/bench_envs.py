"""Environment-stepping and demo-generation speed.

For each task, steps ``make_metaworld_env`` driven by the scripted expert (observations included,
one process, one torch thread) in state mode and in point-cloud mode with each farthest point
sampling backend, side by side in one run; then times the generation of a demo dataset.

Each cell gives wall-clock steps/s and the process's CPU time per step. On a shared machine the
wall-clock rate falls with whatever else runs (the load average is printed before and after);
the CPU time is what the code costs and varies much less.

    python benchmarks/bench_envs.py                       # all of it (a few minutes)
    python benchmarks/bench_envs.py --skip-generation --steps 200
    python benchmarks/bench_envs.py --skip-generation --configs state fpsample
"""

from __future__ import annotations

import argparse
import os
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

_PC = dict(obs=("point_cloud", "agent_pos"), num_points=512, image_size=128, camera="corner4")
CONFIGS = {
    "state": ("state", dict(obs=("state", "agent_pos"))),
    "fpsample": ("point_cloud fpsample", dict(_PC, fps_backend="fpsample")),
    "numpy": ("point_cloud numpy FPS", dict(_PC, fps_backend="numpy")),
    "torch": ("point_cloud torch FPS", dict(_PC, fps_backend="torch")),
    "robot-removed": (
        "point_cloud fpsample, robot removed",
        dict(_PC, fps_backend="fpsample", remove_robot=True),
    ),
}
"""Stepping configurations: command-line name -> (column title, env arguments)."""


def step_rate(task: str, steps: int, **env_kwargs) -> tuple[float, float]:
    """Expert-driven env steps per second (wall clock) and CPU milliseconds per step,
    observations included (resets excluded)."""
    obs = tuple(dict.fromkeys((*env_kwargs.pop("obs"), "full_state")))
    env = make_metaworld_env(task, obs=obs, seed=0, max_episode_steps=500, **env_kwargs)
    expert = ScriptedDemonstrator(task)
    td = env.reset()
    env.rollout(5, expert, auto_reset=False, tensordict=td)  # warm-up: GL context, caches
    done_steps, elapsed, cpu = 0, 0.0, 0.0
    while done_steps < steps:
        td = env.reset()
        start, start_cpu = time.perf_counter(), time.process_time()
        traj = env.rollout(min(150, steps - done_steps), expert, auto_reset=False, tensordict=td)
        elapsed += time.perf_counter() - start
        cpu += time.process_time() - start_cpu
        done_steps += traj.shape[0]
    env.close()
    return done_steps / elapsed, 1e3 * cpu / done_steps


def _load() -> str:
    return "load average " + " / ".join(f"{x:.2f}" for x in os.getloadavg()) + " (1/5/15 min)"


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
    parser.add_argument(
        "--configs",
        nargs="+",
        choices=CONFIGS,
        default=list(CONFIGS),
        help="which stepping configurations to time (default: all)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)

    print(
        f"# {date.today()}  {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread, "
        f"python {platform.python_version()}, torch {torch.__version__}"
    )
    print(f"# before: {_load()}")
    configs = {CONFIGS[name][0]: CONFIGS[name][1] for name in args.configs}
    print(
        f"\nExpert-driven steps/s (wall clock) and CPU ms per step, with observations ({args.steps} "
        "steps, 1 process, 128x128 depth, 512 points)"
    )
    header = f"{'task':<16}" + "".join(f"{name:>40}" for name in configs)
    print(header)
    base_name = CONFIGS["fpsample"][0]
    for task in args.tasks:
        rates = {name: step_rate(task, args.steps, **dict(kw)) for name, kw in configs.items()}
        base = rates[base_name][0] if base_name in rates else None
        cells = []
        for name, (rate, cpu_ms) in rates.items():
            ratio = f" ({rate / base:.2f}x)" if base and name.startswith("point_cloud") else ""
            cells.append(f"{rate:>8.1f}{ratio}, {cpu_ms:.2f} ms CPU")
        print(f"{task:<16}" + "".join(f"{c:>40}" for c in cells), flush=True)
    print(f"# after: {_load()}")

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
