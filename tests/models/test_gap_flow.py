"""gap-flow: the fitted gap law, the exact mixture over the gap, training and serving."""

import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import flowbelief as fb
from flowbelief.cli import main
from flowbelief.data.inputs import InputConfig
from flowbelief.data.tasks import Standardizer
from flowbelief.data.trajectories import DatasetError, TrajectoryDataset
from flowbelief.models.base import FlowModel, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig
from flowbelief.models.gap_flow import GapFlow, GapLaw
from flowbelief.validation import InputError
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate


def _regular(times_per_track):
    """Tracks observed at the given times (x = t, y = -t)."""
    times = np.concatenate([np.asarray(t, dtype=np.float64) for t in times_per_track])
    offsets = np.concatenate([[0], np.cumsum([len(t) for t in times_per_track])])
    obs = np.stack([times, -times], 1)
    return TrajectoryDataset(times, obs.copy(), obs, offsets, state_names=("x", "y"),
                             observation_names=("obs_x", "obs_y"))


def test_fitted_law_recovers_the_simulated_keep_probability():
    data = simulate(VehicleConfig.bimodal(), 3000, seed=1)
    law = GapLaw.fit(data, end=15.0)
    assert law.step == pytest.approx(0.1, rel=1e-6)
    pmf = np.exp(np.array(law.log_pmf))
    survive = np.concatenate([[1.0], 1 - np.cumsum(pmf)[:-1]])
    hazard = pmf[:30] / survive[:30]
    assert hazard.mean() == pytest.approx(0.1, abs=0.005)
    assert np.all(np.abs(hazard - 0.1) < 0.03)


def test_every_point_kept_gives_one_gap():
    data = _regular([np.arange(10) * 0.4, 3.0 + np.arange(7) * 0.4])
    law = GapLaw.fit(data)
    assert law.gaps == 1 and law.log_pmf[0] == pytest.approx(0.0)
    ahead, logw = law.weights(torch.tensor([1.2, 5.0]))
    assert ahead.tolist() == pytest.approx([0.4])
    assert torch.exp(logw).sum(1).tolist() == pytest.approx([1.0, 1.0])


def test_off_grid_times_are_refused_by_name():
    data = _regular([[0.0, 0.1, 0.25, 0.35]])
    with pytest.raises(DatasetError, match="regular time grid"):
        GapLaw.fit(data)


def test_weights_stop_at_the_end_of_the_recording():
    law = GapLaw(0.1, tuple(np.log(0.1) + np.arange(150) * np.log(0.9)), end=15.0)
    ahead, logw = law.weights(torch.tensor([14.7, 0.0]))
    w = torch.exp(logw)
    assert w.sum(1).tolist() == pytest.approx([1.0, 1.0])
    assert torch.isfinite(logw[0]).sum() == 3  # 14.8, 14.9, 15.0
    assert w[0, :3].tolist() == pytest.approx(np.array([1, 0.9, 0.81]) / 2.71)
    with pytest.raises(InputError, match="end of the recording"):
        law.weights(torch.tensor([15.0]))
    assert GapLaw.from_dict(law.to_dict()) == law


def _known_time_flow(seed=0):
    torch.manual_seed(seed)
    config = ModelConfig(3, 2, 1, ConditionerConfig(kind="gru", hidden=8, embedding=4),
                         FlowConfig(family="maf", transforms=3, hidden=(16,)),
                         inputs=InputConfig(), reference=(0, 1))
    std = Standardizer(np.zeros(2), np.ones(2), np.zeros(3), np.ones(3), np.zeros(1),
                       np.ones(1), ahead_loc=np.array([0.5]), ahead_scale=np.array([0.4]))
    model = FlowModel(config, std).double()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return model


def _histories():
    ctx = torch.zeros(2, 4, 3, dtype=torch.float64)
    ctx[0, :, 2] = torch.tensor([0.0, 0.3, 0.4, 0.8])
    ctx[1, :, 2] = torch.tensor([1.0, 1.5, 1.6, 0.0])
    ctx[..., :2] = torch.randn(2, 4, 2, dtype=torch.float64)
    return ctx, torch.tensor([4, 3])


LAW = GapLaw(0.1, tuple(math.log(0.3) + np.arange(12) * math.log(0.7)), end=2.0)


def test_mixture_is_the_weighted_sum_of_the_known_time_beliefs():
    known = _known_time_flow()
    mixed = GapFlow.from_known_time(known, LAW)
    ctx, lengths = _histories()
    x = torch.randn(2, 2, dtype=torch.float64)
    got = mixed.belief(ctx, lengths).log_prob(x)
    for b in range(2):
        t_last = float(ctx[b, lengths[b] - 1, 2])
        ahead, logw = LAW.weights(torch.tensor([t_last], dtype=torch.float64))
        terms = []
        for g in range(ahead.shape[0]):
            if not torch.isfinite(logw[0, g]):
                continue
            # both histories in one batch, as the mixture embeds them
            query = torch.full((2, 1), t_last + float(ahead[g]), dtype=torch.float64)
            query[1 - b] = 1.7
            lp = known.belief(ctx, lengths, query).log_prob(x)
            terms.append(lp[b] + logw[0, g])
        expected = torch.logsumexp(torch.stack(terms), 0)
        assert float(got[b].detach()) == pytest.approx(float(expected.detach()), abs=1e-9)


def test_mixture_density_integrates_to_one_and_samples_agree():
    mixed = GapFlow.from_known_time(_known_time_flow(seed=1), LAW)
    ctx, lengths = _histories()
    belief = mixed.belief(ctx, lengths, samples=20000, seed=0)
    draws = belief.sample(20000, seed=1)  # [S, 2, D]
    for b in range(2):
        x, y = belief.bounds(b, margin=1.0)
        xs, ys, logp = belief.grid(x, y, n=400, index=b)
        cell = (xs[1] - xs[0]) * (ys[1] - ys[0])
        p = np.exp(logp)
        assert p.sum() * cell == pytest.approx(1.0, abs=0.01)
        gx, gy = np.meshgrid(xs, ys, indexing="xy")
        mean = np.array([(gx * p).sum(), (gy * p).sum()]) * cell
        sample_mean = draws[:, b].mean(0).numpy()
        se = draws[:, b].std(0).numpy() / np.sqrt(draws.shape[0])
        assert np.all(np.abs(sample_mean - mean) < 5 * se + 1e-3)
    assert not belief.has_rsample


def test_training_loss_is_the_known_time_likelihood():
    known = _known_time_flow()
    mixed = GapFlow.from_known_time(known, LAW)
    ctx, lengths = _histories()
    target = torch.randn(2, 2, dtype=torch.float64)
    times = torch.tensor([1.1, 1.9], dtype=torch.float64)
    batch = fb.data.tasks.Batch(ctx, lengths, None, target, None, times)
    expected = -known(ctx, lengths, times[:, None]).log_prob(target).mean()
    loss = mixed.training_loss(batch).detach()
    assert float(loss) == pytest.approx(float(expected.detach()), abs=1e-10)
    with pytest.raises(InputError, match="target time"):
        mixed.training_loss(fb.data.tasks.Batch(ctx, lengths, None, target))
    with pytest.raises(InputError, match="takes no query"):
        mixed.belief(ctx, lengths, torch.ones(2, 1, dtype=torch.float64))


def test_from_known_time_refuses_a_model_without_a_query():
    config = ModelConfig(3, 2, 0, ConditionerConfig(kind="gru", hidden=4, embedding=4))
    with pytest.raises(ValueError, match="target time known"):
        GapFlow.from_known_time(FlowModel(config), LAW)


@pytest.fixture(scope="module")
def gap_run(tmp_path_factory, bimodal_small):
    root = tmp_path_factory.mktemp("gap")
    path = root / "b.h5"
    fb.save_dataset(bimodal_small, path)
    result = CliRunner().invoke(main, ["train", "--data", str(path), "--model", "gap-flow",
                                       "--conditioner", "gru", "--iterations", "30",
                                       "--out", str(root / "run")])
    assert result.exit_code == 0, result.output
    return root


def test_cli_trains_evaluates_and_reloads_a_gap_flow(gap_run):
    result = CliRunner().invoke(main, ["evaluate", str(gap_run / "run"), "--json"])
    assert result.exit_code == 0, result.output
    import json

    scores = json.loads(result.output)
    assert scores["model"] == "gap-flow" and np.isfinite(scores["log_likelihood"])
    est = fb.load(gap_run / "run")
    assert isinstance(est.model, GapFlow) and est.model.law.step == pytest.approx(0.1)
    times = np.array([0.0, 0.3, 0.4, 0.9])
    obs = np.random.default_rng(0).normal(size=(4, 2))
    belief = est.belief(times, obs)
    assert belief.batch_shape == () and belief.sample(5).shape == (5, 2)
    # streaming gives the belief of the whole history
    stream = est.stream(1)
    for t, z in zip(times, obs, strict=True):
        streamed = stream.update(t, z)
    x = torch.as_tensor(obs[-1], dtype=streamed.dtype)
    with torch.no_grad():
        assert float(streamed.log_prob(x)) == pytest.approx(float(belief.log_prob(x)), abs=1e-4)


@pytest.mark.parametrize(("flags", "message"), [
    (["--task", "history", "--known-time"], "target time unknown"),
    (["--task", "filter"], "target time unknown"),
])
def test_gap_flow_on_another_task_is_refused_by_name(gap_run, flags, message):
    result = CliRunner().invoke(main, ["train", "--data", str(gap_run / "b.h5"), "--model",
                                       "gap-flow", "--iterations", "2", *flags,
                                       "--out", str(gap_run / "bad")])
    assert result.exit_code != 0
    assert message in result.output and "Traceback" not in result.output


def test_export_refuses_a_gap_flow_by_name(gap_run, tmp_path):
    from flowbelief.export import export_estimator

    with pytest.raises(ValueError, match="only flow models .* 'gap-flow'"):
        export_estimator(fb.load(gap_run / "run"), tmp_path / "m")


def test_training_a_gap_flow_trains_the_known_time_flow(gap_run):
    """Same seed, same pairs, same loss: the weights are the known-time run's, bit for bit
    (so a --known-time run mixed by from_known_time is what gap-flow training gives)."""
    runs = {}
    for name, flags in (("known", ["--known-time"]), ("gap", ["--model", "gap-flow"])):
        result = CliRunner().invoke(main, [
            "train", "--data", str(gap_run / "b.h5"), "--task", "history", *flags,
            "--conditioner", "gru", "--iterations", "20", "--set", "train.eval_every=20",
            "--out", str(gap_run / f"same-{name}"), "-q"])
        assert result.exit_code == 0, result.output
        runs[name] = fb.load(gap_run / f"same-{name}").model.state_dict()
    assert set(runs["known"]) == set(runs["gap"])
    for key, value in runs["known"].items():
        assert torch.equal(value, runs["gap"][key]), key
