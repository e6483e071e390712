"""Cost of the outcome embedding ``z_t`` per env step and per training batch.

Side by side in one run, with the ``cpu`` preset encoder (PointNet 32-64-128, D = 64):

1. per env step: a Meta-World point-cloud env with and without :class:`OutcomeEmbeddingTransform`
   (random actions, observations included), for each cloud size. Inside an env the encoder runs
   after the depth render has (likely) evicted its weights from the caches, so it costs more
   than in a hot loop ("encoder alone");
2. per training batch: sampling ``--batch`` windows of ``--window`` steps from a replay buffer of
   point-cloud transitions (``SliceSampler``), with ``z_t`` computed at sample time (root and
   ``"next"``) vs cached at write time (``append_transform(t, invert=True)``) vs no ``z_t`` at
   all; the encoder cost is the sample-time time minus the no-``z_t`` time, and the cache removes
   ``(sample-time - cached) / (sample-time - none)`` of it (target >= 90%).

    python benchmarks/bench_transforms.py                  # ~1-2 minutes
    python benchmarks/bench_transforms.py --points 512 --steps 100 --repeats 10
"""

from __future__ import annotations

import argparse
import logging
import platform
import statistics
import time
from datetime import date

import torch
from tensordict import TensorDict
from torchrl import torchrl_logger
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler

import torchrl_core  # noqa: F401  (chooses the MuJoCo GL backend first)
from torchrl_core.envs import make_metaworld_env
from torchrl_core.modules import encoder_preset
from torchrl_core.transforms import OutcomeEmbeddingTransform


def _env(task: str, num_points: int, image_size: int, encoder: torch.nn.Module | None):
    env = make_metaworld_env(
        task,
        obs=("point_cloud", "agent_pos"),
        num_points=num_points,
        image_size=image_size,
        seed=0,
        max_episode_steps=500,
    )
    return env if encoder is None else env.append_transform(OutcomeEmbeddingTransform(encoder))


def ms_per_step(env, steps: int) -> float:
    """Milliseconds per random-action step, observations included (reset excluded)."""
    td = env.reset()
    start = time.perf_counter()
    env.rollout(steps, auto_reset=False, tensordict=td)
    return 1e3 * (time.perf_counter() - start) / steps


def encoder_ms(encoder: torch.nn.Module, shape: tuple[int, ...], repeats: int = 50) -> float:
    x = torch.randn(*shape)
    with torch.no_grad():
        encoder(x)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            encoder(x)
            times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def collect(task: str, num_points: int, image_size: int, episodes: int, length: int) -> TensorDict:
    """``episodes`` random-action episodes of ``length`` steps, with an ``"episode"`` id."""
    env = _env(task, num_points, image_size, None)
    parts = []
    for ep in range(episodes):
        td = env.rollout(length, break_when_any_done=False)
        td["episode"] = torch.full((td.shape[0],), ep, dtype=torch.int64)
        parts.append(td)
    env.close()
    return torch.cat(parts)


def make_rb(data: TensorDict, batch: int, window: int, transform=None, invert=False):
    rb = ReplayBuffer(
        storage=LazyTensorStorage(data.shape[0]),
        sampler=SliceSampler(slice_len=window, traj_key="episode", strict_length=True),
        batch_size=batch * window,
    )
    if transform is not None:
        rb.append_transform(transform, invert=invert)
    start = time.perf_counter()
    rb.extend(data)
    return rb, time.perf_counter() - start


def ms_per_sample(rbs: dict[str, ReplayBuffer], repeats: int) -> dict[str, float]:
    """Median milliseconds per ``rb.sample()``, the buffers interleaved to share any drift."""
    for rb in rbs.values():
        rb.sample()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in rbs}
    for _ in range(repeats):
        for name, rb in rbs.items():
            start = time.perf_counter()
            rb.sample()
            times[name].append(time.perf_counter() - start)
    return {name: 1e3 * statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="reach")
    parser.add_argument("--points", type=int, nargs="+", default=[512, 256])
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=150, help="timed env steps per round")
    parser.add_argument("--rounds", type=int, default=3, help="env rounds (best kept)")
    parser.add_argument("--batch", type=int, default=64, help="windows per training batch")
    parser.add_argument("--window", type=int, default=4, help="steps per window")
    parser.add_argument("--episodes", type=int, default=6, help="episodes in the buffer")
    parser.add_argument("--episode-length", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=20, help="timed samples per buffer")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    torchrl_logger.setLevel(logging.WARNING)  # no "Initialized LazyTensorStorage" lines
    encoder = encoder_preset("cpu").build_encoder().eval().requires_grad_(False)

    print(
        f"# {date.today()}  {platform.processor() or platform.machine()}, "
        f"{torch.get_num_threads()} torch thread(s), python {platform.python_version()}, "
        f"torch {torch.__version__}; encoder: cpu preset (PointNet 32-64-128, D=64)"
    )

    print(
        f"\n## z_t per env step ({args.task}, random actions, {args.image_size}x{args.image_size} "
        f"depth, best of {args.rounds} x {args.steps} steps)"
    )
    print(
        f"{'points':>6} | {'env ms/step':>11} | {'env + z_t ms/step':>17} | {'z_t ms/step':>11} | "
        f"{'overhead':>8} | {'encoder alone [1,N,3]':>21}"
    )
    for n in args.points:
        plain = _env(args.task, n, args.image_size, None)
        with_z = _env(args.task, n, args.image_size, encoder)
        for env in (plain, with_z):
            ms_per_step(env, 5)  # warm-up: GL context, caches
        rounds = [(ms_per_step(plain, args.steps), ms_per_step(with_z, args.steps))]
        rounds += [
            (ms_per_step(plain, args.steps), ms_per_step(with_z, args.steps))
            for _ in range(args.rounds - 1)
        ]  # interleaved, to share any drift
        t_plain, t_z = min(r[0] for r in rounds), min(r[1] for r in rounds)
        alone = encoder_ms(encoder, (1, n, 3))
        plain.close()
        with_z.close()
        print(
            f"{n:>6} | {t_plain:>11.2f} | {t_z:>17.2f} | {t_z - t_plain:>11.2f} | "
            f"{(t_z - t_plain) / t_plain:>7.1%} | {alone:>18.2f} ms"
        )

    frames = args.episodes * args.episode_length
    print(
        f"\n## z_t per training batch ({args.batch} windows x {args.window} steps = "
        f"{args.batch * args.window} transitions, root + next encoded; buffer of {frames} "
        f"point-cloud transitions; median of {args.repeats} samples)"
    )
    print(
        f"{'points':>6} | {'no z_t ms':>9} | {'sample-time z_t ms':>18} | {'cached z_t ms':>13} | "
        f"{'encoder ms':>10} | {'removed by cache':>16} | {'one-off write cost':>18}"
    )
    data = collect(args.task, max(args.points), args.image_size, args.episodes, args.episode_length)
    for n in args.points:
        sub = data.clone()
        sub["point_cloud"] = data["point_cloud"][:, :n].contiguous()
        sub["next", "point_cloud"] = data["next", "point_cloud"][:, :n].contiguous()
        none, _ = make_rb(sub, args.batch, args.window)
        at_sample, _ = make_rb(sub, args.batch, args.window, OutcomeEmbeddingTransform(encoder))
        cached, write_s = make_rb(
            sub, args.batch, args.window, OutcomeEmbeddingTransform(encoder), invert=True
        )
        assert "z_t" in cached.storage[:].keys() and "z_t" in cached.sample().keys()
        t = ms_per_sample({"none": none, "sample": at_sample, "cached": cached}, args.repeats)
        cost = t["sample"] - t["none"]
        removed = (t["sample"] - t["cached"]) / cost
        print(
            f"{n:>6} | {t['none']:>9.2f} | {t['sample']:>18.2f} | {t['cached']:>13.2f} | "
            f"{cost:>10.2f} | {removed:>15.1%} | {1e3 * write_s:>11.0f} ms once"
        )
    print(
        "\nTarget: the write-time cache removes >= 90% of the per-batch encoder cost "
        "(the write cost is paid once per stored transition)."
    )


if __name__ == "__main__":
    main()
