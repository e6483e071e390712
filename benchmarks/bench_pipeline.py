"""End-to-end pipeline cost: evaluation throughput (1 env vs several) and the quickstart by stage.

1. Evaluation throughput, side by side in one run: the same MP1-style state policy rolled out
   for a fixed number of full-length episodes with 1 env, several envs stepped together in one
   process (``SerialEnv``: one batched policy call per step) and one process per env
   (``ParallelEnv``). Ratios are against 1 env.
2. The quickstart (``torchrl-core quickstart``) in a fresh folder: total wall time and the time of
   each stage summed over its cells (demos, Stage I, Stage II, Stage III, evaluation).

    python benchmarks/bench_pipeline.py                 # ~12 minutes
    python benchmarks/bench_pipeline.py --skip-quickstart
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from datetime import date
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_core.modules import ObsActionNormalizer
from torchrl_core.pipeline import (
    evaluate_policy,
    make_chunk_actor,
    make_policy_env,
)
from torchrl_core.policies import PolicyConfig, build_policy


def eval_throughput(episodes: int, max_steps: int, settings: list[tuple[str, int, bool]]) -> None:
    cfg = PolicyConfig(
        backbone="mp1", goal="none", obs="state", overrides={"down_dims": (32, 64, 128)}
    )
    data = TensorDict(
        action=torch.rand(100, 4) * 2 - 1, state=torch.randn(100, 18), batch_size=[100]
    )
    torch.manual_seed(0)
    policy, _ = build_policy(cfg, ObsActionNormalizer().fit(data, ["action", "state"]))
    actor = make_chunk_actor(policy, cfg.n_obs_steps, cfg.n_action_steps)
    print(
        f"\nEvaluation throughput: {episodes} episodes of {max_steps} steps (untrained policy, "
        "so every episode runs to its limit), drawer-open, state observations"
    )
    print(f"{'envs':<28}{'episodes/s':>12}{'env steps/s':>14}{'ratio':>8}")
    base = None
    for name, n, parallel in settings:
        env = make_policy_env(
            "drawer-open", cfg, num_envs=n, parallel=parallel, max_episode_steps=max_steps
        )
        env.reset()  # start-up (process spawn) is not part of the throughput
        res = evaluate_policy(actor, env, episodes, max_steps=max_steps)
        env.close()
        rate = res.episodes / res.seconds
        base = base or rate
        print(f"{name:<28}{rate:>12.2f}{rate * max_steps:>14.0f}{rate / base:>7.2f}x")


def quickstart(out: Path) -> None:
    from torchrl_core.pipeline.study import load_study_config, run_study

    start = time.perf_counter()
    result = run_study(load_study_config("quickstart"), out, progress=False)
    wall = time.perf_counter() - start
    print(f"\nQuickstart: {wall:.0f} s wall ({wall / 60:.1f} min) for {result['done']} cells")
    for stage, seconds in result["seconds"].items():
        print(f"  {stage:<12}{seconds:>8.1f} s  ({seconds / wall:5.1%})")
    for record in sorted((out / "cells").rglob("result.json")):
        data = json.loads(record.read_text())
        cell = data["cell"]
        secs = ", ".join(f"{k} {v:.0f}" for k, v in data["seconds"].items())
        print(f"  cell {cell['method']:<10} {secs}; {data['train_iterations_per_second']} it/s")
    print((out / "report" / "report.md").read_text().split("## ")[1][:1500])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--skip-quickstart", action="store_true")
    parser.add_argument("--skip-eval", action="store_true")
    parser.add_argument(
        "--quickstart-out", default=None, help="keep the quickstart's folder here (default: temp)"
    )
    args = parser.parse_args()
    print(
        f"# {date.today()} {platform.machine()} {platform.processor() or ''} python "
        f"{platform.python_version()} torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    if not args.skip_eval:
        eval_throughput(
            args.episodes,
            args.max_steps,
            [
                ("1 env", 1, False),
                ("5 envs, SerialEnv", 5, False),
                ("10 envs, SerialEnv", 10, False),
                ("2 envs, ParallelEnv", 2, True),
                ("10 envs, ParallelEnv", 10, True),
            ],
        )
    if not args.skip_quickstart:
        if args.quickstart_out:
            folder = Path(args.quickstart_out)
            if folder.exists():
                raise SystemExit(f"{folder} exists: the benchmark times a fresh quickstart.")
            quickstart(folder)
        else:
            folder = Path(tempfile.mkdtemp(prefix="bench_quickstart_"))
            try:
                quickstart(folder)
            finally:
                shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
