"""Stage-II goal-prototype construction time as the number of terminal embeddings grows.

K-Means (``method="topk"``, 8 clusters, Top-3, scikit-learn, ``n_init=10``) on ``N`` random
unit-norm ``D=64`` embeddings drawn around a few cluster centres, for ``N`` = 100 ... 10000,
with the plain mean (``method="mean"``) for comparison. Each cell is the median of ``--repeats``
runs; the ratio is to the ``N=100`` case of the same method. (The paper's setting is ~50 demos
x a 5-frame window = ~250 embeddings per task.)

    python benchmarks/bench_prototypes.py              # ~1 minute on 2 CPU cores
    python benchmarks/bench_prototypes.py --repeats 5 --sizes 100 1000
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable

import sklearn
import torch
import torch.nn.functional as F

from torchrl_core.prototypes import build_goal_prototype


def clustered_embeddings(n: int, dim: int, modes: int, seed: int) -> torch.Tensor:
    """``n`` unit vectors around ``modes`` random centres with unequal weights (plus noise)."""
    g = torch.Generator().manual_seed(seed)
    centres = F.normalize(torch.randn(modes, dim, generator=g), dim=-1)
    weights = torch.arange(modes, 0, -1, dtype=torch.float)
    labels = torch.multinomial(weights, n, replacement=True, generator=g)
    return F.normalize(centres[labels] + 0.15 * torch.randn(n, dim, generator=g), dim=-1)


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 300, 1000, 3000, 10000])
    parser.add_argument("--dim", type=int, default=64)
    parser.add_argument("--modes", type=int, default=5, help="true clusters in the data")
    parser.add_argument("--num-clusters", type=int, default=8)
    parser.add_argument("--top-k", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    torch.set_num_threads(os.cpu_count() or 1)
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, "
        f"torch {torch.__version__}, scikit-learn {sklearn.__version__}"
    )
    print(
        f"# D={args.dim}, {args.modes} true modes, topk: num_clusters={args.num_clusters}, "
        f"top_k={args.top_k}, n_init=10; median of {args.repeats} runs"
    )
    print(f"{'N':>7} | {'topk (s)':>9} | {'ratio':>6} | {'mean (ms)':>9} | {'ratio':>6}")
    print(f"{'-' * 7}-+-{'-' * 9}-+-{'-' * 6}-+-{'-' * 9}-+-{'-' * 6}")
    base_topk = base_mean = None
    build_goal_prototype(clustered_embeddings(100, args.dim, args.modes, 0))  # warm-up (imports)
    for n in args.sizes:
        z = clustered_embeddings(n, args.dim, args.modes, seed=n)
        t_topk = median_seconds(
            lambda z=z: build_goal_prototype(
                z, method="topk", num_clusters=args.num_clusters, top_k=args.top_k
            ),
            args.repeats,
        )
        t_mean = median_seconds(
            lambda z=z: build_goal_prototype(z, method="mean"), max(args.repeats, 20)
        )
        base_topk = base_topk or t_topk
        base_mean = base_mean or t_mean
        print(
            f"{n:>7} | {t_topk:>9.3f} | {t_topk / base_topk:>6.1f} | {t_mean * 1e3:>9.3f} | "
            f"{t_mean / base_mean:>6.1f}"
        )


if __name__ == "__main__":
    main()
