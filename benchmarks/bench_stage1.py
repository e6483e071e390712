"""Stage-I (outcome encoder) training throughput and the quality reached in a few CPU minutes.

1. Throughput: samples/s of full Stage-I steps (anchor + positive + M negatives + one auxiliary
   frame encoded per sample, forward + backward + AdamW) for the point-cloud encoder at CPU and
   paper scale and for the state encoder, side by side in one run.
2. Quality: train the CPU-scale point-cloud encoder for ``--minutes`` on one task's 50
   action-free + 10 failed demos (generated if missing) and report the held-out diagnostics.

    python benchmarks/bench_stage1.py                      # ~8 minutes
    python benchmarks/bench_stage1.py --minutes 1 --skip-throughput
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from datetime import date
from pathlib import Path

import torch

import torchrl_core  # noqa: F401  (chooses the MuJoCo GL backend first)
from torchrl_core.data import (
    DemoDataset,
    ObservationConfig,
    build_outcome_frames,
    generate_task_datasets,
    make_terminal_contrastive_buffer,
)
from torchrl_core.modules import encoder_preset
from torchrl_core.objectives import OutcomeRepresentationLoss
from torchrl_core.pipeline import TRAINING_PRESETS, OutcomeTrainingConfig, train_outcome_encoder


def ensure_demos(root: Path, task: str) -> list[Path]:
    counts = {"action_free": 50, "failed": 10}
    paths = generate_task_datasets(
        task,
        root,
        counts,
        workers=2,
        resume=True,
        progress=False,
        observation=ObservationConfig(obs=("point_cloud", "agent_pos", "state")),
    )
    return list(paths.values())


def throughput(
    datasets,
    obs_key,
    preset,
    *,
    num_points=None,
    batch_size=32,
    num_negatives=16,
    steps=8,
    num_step_frames=8,
):
    data = [DemoDataset(p) for p in datasets]
    rb = make_terminal_contrastive_buffer(
        data,
        obs_key=obs_key,
        batch_size=batch_size,
        num_negatives=num_negatives,
        num_points=num_points,
        num_step_frames=num_step_frames,
    )
    in_dim = build_outcome_frames(data[:1], obs_key).get(obs_key).shape[-1]
    cfg = encoder_preset(
        preset, obs_key=obs_key, **({"in_dim": in_dim} if preset == "state" else {})
    )
    loss = OutcomeRepresentationLoss(cfg.build_encoder(), cfg.build_heads())
    loss.set_observation_key(obs_key)
    opt = torch.optim.AdamW(loss.parameters(), lr=1e-3)

    def one_step():
        out = loss(rb.sample())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad()
        total.backward()
        opt.step()

    one_step()  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        one_step()
    return steps * batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--data", default="data/demos")
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--skip-throughput", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(2)
    print(
        f"# {date.today()}  {platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}"
    )
    datasets = ensure_demos(Path(args.data), args.task)

    if not args.skip_throughput:
        print(
            "\nStage-I throughput (batch 32; per sample: anchor, positive, M negatives, K=8 aux frames)"
        )
        rows = [
            ("point cloud, cpu preset (32-64-128), 128 pts, M=8", "point_cloud", "cpu", 128, 8),
            ("point cloud, cpu preset (32-64-128), 256 pts, M=16", "point_cloud", "cpu", 256, 16),
            (
                "point cloud, paper preset (64-128-256), 512 pts, M=16",
                "point_cloud",
                "paper",
                None,
                16,
            ),
            ("state, state preset (256-256), M=8", "state", "state", None, 8),
        ]
        base = None
        for name, key, preset, pts, m in rows:
            rate = throughput(datasets, key, preset, num_points=pts, num_negatives=m)
            base = base or rate
            print(f"  {name:<50} {rate:>9.1f} samples/s  ({rate / base:.2f}x)")

    with tempfile.TemporaryDirectory() as tmp:
        cfg = OutcomeTrainingConfig(
            data=[str(p) for p in datasets],
            out=str(Path(tmp) / "run"),
            **TRAINING_PRESETS["cpu"],
            max_steps=100_000,
            max_minutes=args.minutes,
            eval_fraction=0.2,
        )
        result = train_outcome_encoder(cfg, progress=False)
        diag = result.diagnostics
        plot = Path("outputs/bench_stage1_embeddings.png")
        plot.parent.mkdir(exist_ok=True)
        plot.write_bytes(Path(diag["plot"]).read_bytes())
    print(
        f"\nQuality after {result.seconds / 60:.1f} min of CPU training ({result.steps} steps, "
        f"{result.samples_per_second:.1f} samples/s), {args.task}, 50 action-free + 10 failed demos, "
        f"20% held out ({diag['eval_episodes']} demos):"
    )
    for key, target in (
        ("terminal_retrieval_top1", None),
        ("ttg_mae", "<= 0.10"),
        ("terminal_auroc", ">= 0.95"),
    ):
        print(f"  {key:<26} {diag[key]:.3f}" + (f"   (target {target})" if target else ""))
    print(f"  embeddings plot -> {plot}")
    print(json.dumps({k: v for k, v in diag.items() if k != "plot"}))


if __name__ == "__main__":
    main()
