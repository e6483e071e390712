"""One point-cloud Stage-III training step, profiled: data, PointNet, UNet, backward, optimiser.

Builds the DP3-style policy of :func:`torchrl_core.pipeline.build_policy` (``cpu`` preset), feeds it
windows sampled from a :class:`~torchrl_core.data.ChunkWindowBuffer` of synthetic episodes (the
sampler's cost is the real one), and reports, side by side in one run:

- training iterations/s for each (points, horizon, batch) cell, and the ratio to the first cell;
- the time split of one step: sampling, observation encoder (PointNet + agent_pos MLP) forward,
  denoiser forward and loss, backward, optimiser (+ EMA-free: the EMA is not in the step);
- the step's FLOP rate (counted by ``torch.utils.flop_counter``) against this CPU's measured
  float32 matmul peak (a 1024x1024 matmul in a loop, same thread count).

    .venv/bin/python benchmarks/bench_point_cloud_step.py --threads 2
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch
from tensordict import TensorDict

from torchrl_core.data import ChunkWindowBuffer
from torchrl_core.modules import ObsActionNormalizer, PointNetEncoder, unet1d
from torchrl_core.policies import PolicyConfig, build_policy


def _amax_forward(self, points: torch.Tensor) -> torch.Tensor:
    return self.projection(self.point_mlp(points).amax(dim=-2))


@contextlib.contextmanager
def kernels(current: bool):
    """``current=False`` restores the kernels before the speed work of issue 19 for an A/B in one
    run: oneDNN convolutions at every length (no matmul path) and an ``amax`` point pool."""
    if current:
        yield
        return
    saved = unet1d._MATMUL_CONV_MAX_LENGTH, PointNetEncoder.forward
    unet1d._MATMUL_CONV_MAX_LENGTH, PointNetEncoder.forward = 0, _amax_forward
    try:
        yield
    finally:
        unet1d._MATMUL_CONV_MAX_LENGTH, PointNetEncoder.forward = saved


def _frames(num_points: int, episodes: int = 10, steps: int = 150) -> list[TensorDict]:
    g = torch.Generator().manual_seed(0)
    out = []
    for e in range(episodes):
        n = steps
        done = torch.zeros(n, 1, dtype=torch.bool)
        done[-1] = True
        out.append(
            TensorDict(
                {
                    "point_cloud": torch.rand(n, num_points, 3, generator=g),
                    "agent_pos": torch.rand(n, 9, generator=g),
                    "action": torch.rand(n, 4, generator=g) * 2 - 1,
                    "episode": torch.full((n,), e),
                    "step_count": torch.arange(n),
                    "task_id": torch.zeros(n, dtype=torch.long),
                    "next": {"done": done},
                },
                batch_size=[n],
            )
        )
    return out


def _setup(
    num_points: int,
    horizon: int,
    n_action_steps: int,
    batch: int,
    fused: int,
    current_kernels: int,
    backbone: str,
):
    cfg = PolicyConfig(
        backbone=backbone,
        obs="point_cloud",
        num_points=num_points,
        horizon=horizon,
        n_obs_steps=2,
        n_action_steps=n_action_steps,
    )
    frames = _frames(num_points)
    norm = ObsActionNormalizer().fit(torch.cat(frames), cfg.normalized_keys)
    buffer = ChunkWindowBuffer(
        frames,
        obs_keys=list(cfg.obs_keys),
        horizon=horizon,
        n_obs_steps=2,
        anchor_keys=("task_id",),
        batch_size=batch,
        seed=0,
    )
    policy, loss = build_policy(cfg, norm)
    # fused: what train_policy uses (one kernel for every tensor); 0: the per-tensor loop
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, fused=bool(fused))
    return policy, loss, buffer, opt


def _step(policy, loss, buffer, opt) -> None:
    batch = buffer.sample()
    out = loss(policy.loss_inputs(batch))
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    opt.zero_grad(set_to_none=True)
    total.backward()
    opt.step()


def iterations_per_second(cell: tuple, steps: int, backbone: str) -> float:
    policy, loss, buffer, opt = _setup(*cell, backbone)
    with kernels(bool(cell[5])):
        for _ in range(3):
            _step(policy, loss, buffer, opt)
        t = time.perf_counter()
        for _ in range(steps):
            _step(policy, loss, buffer, opt)
        return steps / (time.perf_counter() - t)


def profile(cell: tuple, steps: int, backbone: str) -> dict[str, float]:
    """Milliseconds per step in each part (synchronous CPU: wall times add up)."""
    policy, loss, buffer, opt = _setup(*cell, backbone)
    parts = dict.fromkeys(
        ["sample", "obs encoder", "denoiser + loss", "backward", "optimiser"], 0.0
    )
    with kernels(bool(cell[5])):
        _profile_steps(policy, loss, buffer, opt, steps, parts)
    return parts


def _profile_steps(policy, loss, buffer, opt, steps: int, parts: dict[str, float]) -> None:
    for i in range(steps + 3):
        t0 = time.perf_counter()
        batch = buffer.sample()
        t1 = time.perf_counter()
        history = policy.normalizer.normalize(
            TensorDict(
                {k: batch["observation", k] for k in policy.obs_keys}, batch_size=batch.batch_size
            )
        )
        feat = policy.obs_encoder(history)
        cond = policy.goal(feat, None, None)
        t2 = time.perf_counter()
        td = TensorDict(
            {
                "condition": cond,
                "action_chunk": policy.normalizer.normalize_action(batch["action_chunk"]),
                "action_is_pad": batch["action_is_pad"],
            },
            batch_size=batch.batch_size,
        )
        out = loss(td)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        t3 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        total.backward()
        t4 = time.perf_counter()
        opt.step()
        t5 = time.perf_counter()
        if i >= 3:
            for k, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
                parts[k] += dt * 1000 / steps


def step_flops(cell: tuple, backbone: str) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    policy, loss, buffer, opt = _setup(*cell, backbone)
    batch = buffer.sample()
    with kernels(bool(cell[5])), FlopCounterMode(display=False) as counter:
        out = loss(policy.loss_inputs(batch))
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    return float(counter.get_total_flops())


def matmul_peak(seconds: float = 2.0) -> float:
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    for _ in range(3):
        a @ b
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < seconds:
        a @ b
        n += 1
    return n * 2 * 1024**3 / (time.perf_counter() - t)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--backbone", default="dp3", choices=["dp3", "mp1"])
    parser.add_argument(
        "--cells",
        nargs="+",
        default=[
            "512,16,8,64,0,0",
            "512,4,3,64,0,0",
            "512,4,3,64,1,0",
            "512,4,3,64,1,1",
            "512,4,3,32,1,1",
            "256,4,3,64,1,1",
            "128,4,3,64,1,1",
        ],
        help="points,horizon,n_action_steps,batch,fused,kernels (fused 1: fused AdamW, as "
        "train_policy; kernels 1: today's matmul convolutions at short lengths and max pool, "
        "0: oneDNN everywhere and amax, as before)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cells = [tuple(int(x) for x in c.split(",")) for c in args.cells]
    peak = matmul_peak()
    print(
        f"# {args.backbone}, cpu preset, {args.threads} torch threads; float32 matmul peak {peak / 1e9:.1f} GFLOP/s"
    )
    print(
        "| points | horizon | executed | batch | fused AdamW | kernels | it/s | ratio | "
        "GFLOP/step | GFLOP/s | % of peak |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    base = None
    for cell in cells:
        its = iterations_per_second(cell, args.steps, args.backbone)
        base = base or its
        fl = step_flops(cell, args.backbone)
        print(
            f"| {cell[0]} | {cell[1]} | {cell[2]} | {cell[3]} | {'yes' if cell[4] else 'no'} | {'now' if cell[5] else 'before'} | {its:.2f} | {its / base:.2f}x | {fl / 1e9:.2f} | {fl * its / 1e9:.1f} | {100 * fl * its / peak:.0f}% |",
            flush=True,
        )
    print("\nTime split of one step (ms):")
    # the first cell, and the gate setting before and after the kernels when listed
    for cell in dict.fromkeys(cells[min(i, len(cells) - 1)] for i in (0, 2, 3)):
        parts = profile(cell, args.steps, args.backbone)
        total = sum(parts.values())
        print(
            f"- {cell}: "
            + ", ".join(f"{k} {v:.1f} ({100 * v / total:.0f}%)" for k, v in parts.items())
            + f"; total {total:.1f}"
        )


if __name__ == "__main__":
    main()
