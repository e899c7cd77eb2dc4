"""Streamed task data: the same pairs and batches as in memory, with a bounded cache."""

import numpy as np
import pytest
import torch
from conftest import train_interrupted

from flowbelief.config import DataConfig, RunConfig, TrainConfig
from flowbelief.data import hdf5 as datasets
from flowbelief.data.blocks import BlockTaskData, block_split, read_part
from flowbelief.data.inputs import InputConfig
from flowbelief.data.published import save_published
from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.data.trajectories import concatenate
from tests.data.angles import pendulum


@pytest.fixture(scope="module")
def data_file(tmp_path_factory, request):
    from flowbelief.vehicle.model import VehicleConfig
    from flowbelief.vehicle.simulator import simulate

    path = tmp_path_factory.mktemp("stream") / "bimodal.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 250, seed=2), path)
    return path


def equal_batches(a, b):
    assert torch.equal(a.lengths, b.lengths)
    assert torch.equal(a.context, b.context)
    assert torch.equal(a.target, b.target)
    assert (a.query is None) == (b.query is None)
    if a.query is not None:
        assert torch.equal(a.query, b.query)


@pytest.mark.parametrize("task", [TaskConfig(kind="history"),
                                  TaskConfig(kind="history", window=3, known_time=True),
                                  TaskConfig(kind="filter"), TaskConfig(kind="temporal")])
def test_batches_equal_the_in_memory_ones(data_file, task):
    memory = build_task(datasets.load(data_file), task)
    stream = BlockTaskData(data_file, task, cache_blocks=2, block_trajectories=60)
    assert len(stream) == len(memory) and stream.num_blocks == 5
    index = torch.randint(len(memory), (300,), generator=torch.Generator().manual_seed(0))
    equal_batches(stream.batch(index), memory.batch(index))
    equal_batches(stream.batch(torch.arange(7)), memory.batch(torch.arange(7)))
    streamed, held = stream.batch(index).sequence, memory.batch(index).sequence
    # block-local sequence ids, made unique across blocks: the same nesting as in memory
    assert torch.equal(streamed[:, None] == streamed[None], held[:, None] == held[None])
    assert len(stream._cache) <= 2  # noqa: SLF001 - the bound itself is the subject


def test_split_parts_and_standardizer(data_file):
    task = TaskConfig(kind="history")
    fractions = (0.6, 0.2, 0.2)
    whole = datasets.load(data_file)
    parts = []
    for name, k in (("train", 0), ("val", 1), ("test", 2)):
        blocks = [whole.subset(np.arange(s, min(s + 60, 250))[block_split(
            min(60, 250 - s), fractions, 4, b, k)]) for b, s in enumerate(range(0, 250, 60))]
        expected = concatenate(blocks)
        got = read_part(data_file, fractions, 4, name, block_trajectories=60)
        assert np.array_equal(got.times, expected.times)
        assert np.array_equal(got.offsets, expected.offsets)
        parts.append(len(got))
    assert sum(parts) == 250
    train = concatenate([whole.subset(np.arange(s, min(s + 60, 250))[block_split(
        min(60, 250 - s), fractions, 4, b, 0)]) for b, s in enumerate(range(0, 250, 60))])
    memory = build_task(train, task)
    stream = BlockTaskData(data_file, task, fractions, 4, "train", cache_blocks=1,
                               block_trajectories=60)
    index = torch.randperm(len(memory))[:200]
    equal_batches(stream.batch(index), memory.batch(index))
    a, b = stream.fit_standardizer(), memory.fit_standardizer(train)
    for name in ("target_loc", "target_scale", "context_loc", "context_scale"):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=1e-12), name


def test_sampling_windows_are_bounded_and_seeded(data_file):
    task = TaskConfig(kind="history")
    stream = BlockTaskData(data_file, task, cache_blocks=2, block_trajectories=30,
                               round_iterations=5)
    g = torch.Generator().manual_seed(0)
    seen = set()
    for it in range(40):
        window = stream.window(it, seed=3)
        assert 1 <= len(window) <= 2 and np.array_equal(window, stream.window(it, seed=3))
        index = stream.draw(64, it, g, seed=3).numpy()
        blocks = set(np.searchsorted(stream.cumulative, index, side="right") - 1)
        assert blocks <= set(window)
        stream.batch(index)
        seen |= blocks
    assert len(seen) > 4  # the windows move over the file
    assert stream.loads <= 2 + 8  # one new block per round of 5 steps, no thrashing
    everything = BlockTaskData(data_file, task, cache_blocks=10, block_trajectories=30)
    a = everything.draw(64, 0, torch.Generator().manual_seed(1))
    assert torch.equal(a, torch.randint(len(everything), (64,),
                                        generator=torch.Generator().manual_seed(1)))


def test_prefetching_changes_nothing_but_the_timing(data_file):
    task = TaskConfig(kind="history")
    streams = [BlockTaskData(data_file, task, cache_blocks=2, block_trajectories=30,
                                 round_iterations=3, prefetch=on) for on in (True, False)]
    generators = [torch.Generator().manual_seed(2) for _ in streams]
    for it in range(30):
        a, b = (s.batch(s.draw(50, it, g, seed=1)) for s, g in zip(streams, generators,
                                                                      strict=True))
        equal_batches(a, b)
    assert streams[0].loads == streams[1].loads  # the same blocks, read ahead or not
    assert len(streams[0]._pending) <= 2  # noqa: SLF001 - the bound itself is the subject
    for stream in streams:
        stream.close()


def streamed_config(path, iterations=20):
    from flowbelief.config import ModelSpec
    from flowbelief.models.conditioners import ConditionerConfig
    from flowbelief.models.flows import FlowConfig

    # 5 blocks of 50 trajectories, 2 in the cache, a new block every 5 steps
    return RunConfig(
        data=DataConfig(path=str(path), streaming=True, cache_blocks=2, round_iterations=5,
                        block_trajectories=50),
        task=TaskConfig(kind="history"),
        model=ModelSpec(conditioner=ConditionerConfig(kind="gru", hidden=8),
                        flow=FlowConfig(transforms=2, hidden=(16,))),
        train=TrainConfig(iterations=iterations, batch_size=64, eval_every=10, val_size=300))


def test_streamed_training_run_and_evaluation(tmp_path, data_file):
    from flowbelief.runs.pipeline import evaluate_run, train_run

    summary = train_run(streamed_config(data_file), tmp_path / "s", progress=False)
    assert summary["iterations"] == 20 and np.isfinite(summary["best_val_log_likelihood"])
    result = evaluate_run(tmp_path / "s", coverage_contexts=50)
    assert result["n"] > 0 and np.isfinite(result["log_likelihood"])
    test = read_part(data_file, (0.8, 0.1, 0.1), 0, "test", block_trajectories=50)
    assert result["n"] == len(build_task(test, TaskConfig(kind="history")))


def test_streamed_run_resumes_exactly(tmp_path, data_file, monkeypatch):
    from flowbelief.files import read_checkpoint
    from flowbelief.runs.pipeline import train_run

    config = streamed_config(data_file, iterations=30)
    train_run(config, tmp_path / "straight", progress=False)
    train_interrupted(config, tmp_path / "resumed", 13, monkeypatch)
    train_run(config, tmp_path / "resumed", resume=True, progress=False)
    a = read_checkpoint(tmp_path / "straight" / "model.pt")["state_dict"]
    b = read_checkpoint(tmp_path / "resumed" / "model.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_streaming_refuses_other_layouts(tmp_path, bimodal_small):
    from flowbelief.data.trajectories import DatasetError

    save_published(bimodal_small, tmp_path / "p.h5")
    with pytest.raises(DatasetError, match="streaming reads flowbelief"):
        BlockTaskData(tmp_path / "p.h5", TaskConfig())


def _imported(bimodal_small, scale=1.0):
    """Recorded data as ``flowbelief import`` writes it: no states, named trajectories."""
    small = bimodal_small.subset(range(120))
    return datasets.TrajectoryDataset(
        small.times + 1000.0, np.zeros((small.num_points, 0)), small.observations * scale,
        small.offsets, (), ("px", "py"), {"layout": "imported", "time_name": "t"},
        trajectory_names=[f"car{m}" for m in range(120)])


def test_imported_data_streams_with_its_default_target(tmp_path, bimodal_small):
    """The default target (the observations: no states), the trajectory names and the
    imported data's time standardization are those of in-memory training."""
    data = _imported(bimodal_small)
    path = datasets.save(data, tmp_path / "imported.h5")
    task = TaskConfig(kind="history", known_time=True)
    stream = BlockTaskData(path, task, cache_blocks=1, block_trajectories=50)
    memory = build_task(data, task)
    assert stream.config.target == memory.config.target == ("px", "py")
    assert len(stream) == len(memory) and stream.skipped == memory.skipped
    index = torch.randperm(len(memory), generator=torch.Generator().manual_seed(1))[:150]
    equal_batches(stream.batch(index), memory.batch(index))
    a, b = stream.fit_standardizer(), memory.fit_standardizer(data)
    for name in ("target_loc", "target_scale", "context_loc", "context_scale", "query_loc",
                 "query_scale"):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=1e-9), name
    assert b.context_loc[-1] > 1000  # the clock is standardized: the comparison means it
    part = read_part(path, (0.5, 0.25, 0.25), 0, "val", block_trajectories=50)
    assert part.trajectory_names and all(n.startswith("car") for n in part.trajectory_names)


def test_streaming_refuses_values_beyond_float32(tmp_path, bimodal_small):
    from flowbelief.data.trajectories import DatasetError

    path = datasets.save(_imported(bimodal_small, scale=1e37), tmp_path / "huge.h5")
    with pytest.raises(DatasetError, match="float32"):
        BlockTaskData(path, TaskConfig(kind="history"), block_trajectories=50)
    with pytest.raises(DatasetError, match="speed"):
        BlockTaskData(path, TaskConfig(kind="history", target=("speed",)))


def test_a_streamed_run_describes_its_data(tmp_path, data_file):
    from flowbelief.files import read_json
    from flowbelief.runs.pipeline import train_run

    config = RunConfig(data=DataConfig(path=str(data_file), streaming=True,
                                       block_trajectories=60),
                       task=TaskConfig(kind="history"),
                       train=TrainConfig(iterations=2, batch_size=16, eval_every=2,
                                         val_size=50))
    train_run(config, tmp_path / "run", progress=False)
    described = read_json(tmp_path / "run" / "data.json")
    assert described["target"] == ["x", "y"]
    assert sum(described["trajectories"].values()) == 250
    assert described["trajectories"]["train"] == len(
        read_part(data_file, config.data.split, 0, "train", block_trajectories=60))
    assert (tmp_path / "run" / "metrics.json").exists()


def test_cv_kalman_needs_the_data_in_memory(tmp_path, data_file):
    from flowbelief.config import ConfigError, ModelSpec
    from flowbelief.runs.pipeline import train_run

    config = RunConfig(data=DataConfig(path=str(data_file), streaming=True,
                                       block_trajectories=60),
                       task=TaskConfig(kind="history"), model=ModelSpec(kind="cv-kalman"))
    with pytest.raises(ConfigError, match="data.streaming"):
        train_run(config, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "config.toml").exists()


def test_streamed_angles_are_the_in_memory_ones(tmp_path):
    path = datasets.save(pendulum(count=90), tmp_path / "pendulum.h5")
    task = TaskConfig(kind="filter", min_history=2, target=("theta", "omega"))
    memory = build_task(datasets.load(path), task)
    stream = BlockTaskData(path, task, cache_blocks=2, block_trajectories=40)
    assert stream.circular == memory.circular == (0,)
    equal_batches(stream.batch(torch.arange(len(stream))), memory.batch())
    s = stream.fit_standardizer(inputs=InputConfig())
    assert s.circular == (0,) and (s.target_loc[0], s.target_scale[0]) == (0.0, 1.0)
    assert (s.head_loc[0], s.head_scale[0]) == (0.0, 1.0)
    reference = memory.fit_standardizer(inputs=InputConfig())
    assert np.allclose(s.head_scale, reference.head_scale)
