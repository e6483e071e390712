"""Demo generation across backends (``data.generation``): serial, processes, Ray actors.

The reference is the serial run. Every other backend must give it bitwise: the same kept and
rejected seeds, the same episodes, key for key. The spec is chosen so that rejection sampling is
exercised (the expert misses reach's horizon of 45 steps on some seeds), since keeping results in
seed order is what makes the backends agree. A Ray actor whose process is SIGKILLed from inside
(once, guarded by a marker file) must be replaced and its seeds re-run, the result unchanged; one
that dies on every try must end in a clear error, not a dropped episode.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import sys
from pathlib import Path

import pytest
import torch

import torchrl_core  # noqa: F401  (chooses the MuJoCo GL backend)
from torchrl_core.cli import main as cli_main
from torchrl_core.data import (
    GENERATION_BACKENDS,
    DemoDataset,
    DemoSpec,
    ObservationConfig,
    check_generation_backend,
    generate_demo_dataset,
    generate_demos,
    generate_task_datasets,
)
from torchrl_core.data import generation as generation_module
from torchrl_core.data.generation import _EpisodeWorker

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(
    not HAS_RAY, reason='Ray is optional: pip install "torchrl-core[ray]"'
)

SPEC = DemoSpec(
    "reach",
    "robot",
    4,
    observation=ObservationConfig(obs=("state", "agent_pos")),
    max_episode_steps=45,
)
KILL_SEED = 3  # a kept seed, second in the window of the second actor
MARKER_ENV = "TORCHRL_CORE_TEST_KILL_MARKER"


class KillOnceWorker(_EpisodeWorker):
    """The real episode worker, but its process SIGKILLs itself after rolling out ``KILL_SEED``.

    (After the rollout, not before: the reply of the seed the actor finished just before must
    have left the process, else that seed is lost with it and is the one re-run first.) The
    marker file named by ``$TORCHRL_CORE_TEST_KILL_MARKER`` makes it a transient fault: only the
    first process to get there dies.
    """

    def __call__(self, seed: int):
        out = super().__call__(seed)
        marker = os.environ[MARKER_ENV]
        if seed == KILL_SEED and not os.path.exists(marker):
            Path(marker).touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return out


class KillAlwaysWorker(_EpisodeWorker):
    """A persistent fault: every process dies on ``KILL_SEED``."""

    def __call__(self, seed: int):
        out = super().__call__(seed)
        if seed == KILL_SEED:
            os.kill(os.getpid(), signal.SIGKILL)
        return out


def assert_bitwise_equal(a, b) -> None:
    keys_a = set(a.keys(include_nested=True, leaves_only=True))
    keys_b = set(b.keys(include_nested=True, leaves_only=True))
    assert keys_a == keys_b
    assert a.batch_size == b.batch_size
    for key in keys_a:
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert torch.equal(x, y), key


@pytest.fixture(scope="module")
def reference():
    episodes, info = generate_demos(SPEC, progress=False)
    assert info["backend"] == "serial"
    assert info["rejected_seeds"], "the spec must exercise rejection sampling"
    assert len(info["seeds"]) == SPEC.num_episodes and KILL_SEED in info["seeds"]
    return episodes, info


def same_seeds(info, ref_info) -> bool:
    return (info["seeds"], info["rejected_seeds"]) == (
        ref_info["seeds"],
        ref_info["rejected_seeds"],
    )


def test_bad_input_names_the_accepted_values(tmp_path, capsys):
    assert GENERATION_BACKENDS == ("serial", "processes", "ray")
    assert check_generation_backend(None, 1) == "serial"
    assert check_generation_backend(None, 3) == "processes"  # the historical default
    assert check_generation_backend("processes", 1) == "processes"
    with pytest.raises(ValueError, match=r"accepted values: \['serial', 'processes', 'ray'\]"):
        generate_demos(SPEC, backend="dask", progress=False)
    for workers in (0, -2):
        with pytest.raises(ValueError, match="workers must be an integer >= 1"):
            generate_demos(SPEC, workers=workers, progress=False)
    for workers in (1.5, True):
        with pytest.raises(TypeError, match="workers must be an integer"):
            generate_demos(SPEC, workers=workers, progress=False)
    with pytest.raises(ValueError, match="serial generation backend runs in this process"):
        generate_demos(SPEC, backend="serial", workers=2, progress=False)
    with pytest.raises(ValueError, match="max_retries"):
        generate_demos(SPEC, backend="ray", workers=2, max_retries=-1, progress=False)
    # refused before any dataset is written
    with pytest.raises(ValueError, match="accepted values"):
        generate_task_datasets("reach", tmp_path, {"robot": 1}, backend="threads", progress=False)
    with pytest.raises(ValueError, match="accepted values"):
        generate_demo_dataset(SPEC, tmp_path / "d", backend="threads", progress=False)
    assert list(tmp_path.iterdir()) == []
    # the CLI's switch
    with pytest.raises(SystemExit):
        cli_main(["generate", "--backend", "threads", "--out", str(tmp_path)])
    assert "invalid choice 'threads'" in capsys.readouterr().err
    argv = ["generate", "--backend", "serial", "--workers", "2", "--out", str(tmp_path)]
    assert cli_main(argv) == 2
    assert "serial generation backend runs in this process" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_study_demo_backend_key():
    from torchrl_core.pipeline import StudyConfig

    assert StudyConfig(name="s", tasks=["reach"], methods=["mp1"]).demo_backend == "processes"
    assert StudyConfig(name="s", tasks=["reach"], methods=["mp1"], demo_backend="ray").demo_backend
    with pytest.raises(ValueError, match="accepted values"):
        StudyConfig(name="s", tasks=["reach"], methods=["mp1"], demo_backend="threads")


def test_ray_backend_without_ray_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed
    with pytest.raises(ImportError, match=r'pip install "torchrl-core\[ray\]"'):
        generate_demos(SPEC, backend="ray", workers=2, progress=False)


def test_processes_give_the_serial_dataset(reference, tmp_path):
    ref, ref_info = reference
    path = generate_demo_dataset(
        SPEC, tmp_path / "d", backend="processes", workers=2, progress=False
    )
    ds = DemoDataset(path)
    assert (ds.metadata["backend"], ds.metadata["workers"]) == ("processes", 2)
    assert same_seeds(ds.metadata, ref_info)
    assert_bitwise_equal(ds.data, ref)


@pytest.fixture(scope="module")
def ray_runtime(tmp_path_factory):
    import ray

    marker = tmp_path_factory.mktemp("ray_fault") / "killed"
    # the actors unpickle this module's fault-injecting workers
    path = os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    env = {"PYTHONPATH": path, "OMP_NUM_THREADS": "1", MARKER_ENV: str(marker)}
    ray.init(
        num_cpus=2, include_dashboard=False, logging_level="WARNING", runtime_env={"env_vars": env}
    )
    try:
        yield marker
    finally:
        ray.shutdown()


@needs_ray
def test_one_ray_actor_gives_the_serial_episodes(reference, ray_runtime):
    # two actors are checked against serial by the kill test below (with the fault)
    ref, ref_info = reference
    episodes, info = generate_demos(SPEC, backend="ray", workers=1, progress=False)
    assert (info["backend"], info["workers"], info["actor_restarts"]) == ("ray", 1, [])
    assert same_seeds(info, ref_info)
    assert_bitwise_equal(episodes, ref)


@needs_ray
def test_killed_ray_actor_is_replaced_and_the_result_unchanged(reference, ray_runtime, monkeypatch):
    ref, ref_info = reference
    marker = ray_runtime
    assert not marker.exists()
    monkeypatch.setattr(generation_module, "_EpisodeWorker", KillOnceWorker)
    episodes, info = generate_demos(SPEC, backend="ray", workers=2, progress=False)
    assert marker.exists()  # the fault did fire, in an actor
    assert [(r["seed"], r["attempt"]) for r in info["actor_restarts"]] == [(KILL_SEED, 1)]
    assert "Actor" in info["actor_restarts"][0]["reason"]
    assert same_seeds(info, ref_info)
    assert_bitwise_equal(episodes, ref)  # nothing dropped, nothing duplicated


@needs_ray
def test_ray_actor_dying_every_time_is_a_clear_error(ray_runtime, monkeypatch):
    monkeypatch.setattr(generation_module, "_EpisodeWorker", KillAlwaysWorker)
    with pytest.raises(RuntimeError, match=rf"seed {KILL_SEED} died 1 time\(s\) \(max_retries=0\)"):
        generate_demos(SPEC, backend="ray", workers=1, max_retries=0, progress=False)
