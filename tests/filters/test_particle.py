import json
import math

import numpy as np
import pytest
import torch

from flowbelief.data.tasks import TaskConfig, build_task
from flowbelief.filters.convergence import convergence
from flowbelief.filters.gaussian import gaussian_mixture
from flowbelief.filters.linear import LinearGaussianModel
from flowbelief.filters.particle import ParticleFilter, run_particle_filter
from flowbelief.filters.time_grid import TimeGrid, gap_log_probs
from flowbelief.filters.ukf import UnscentedFilter
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

from .conftest import batch_of

# --- a linear-Gaussian model with its exact (Kalman) answer --------------------------------
STEPS, KEEP = 24, 0.3


def _linear_model() -> LinearGaussianModel:
    a = np.eye(4)
    a[0, 2] = a[1, 3] = 1.0
    noise = np.zeros((4, 2))
    noise[2, 0] = noise[3, 1] = 0.05
    return LinearGaussianModel(a, noise, np.eye(2, 4), np.eye(2),
                               np.array([0.0, 0.0, 1.0, 0.5]), STEPS)


def _linear_data(model, n, seed, known):
    """Simulated histories: observations at kept steps, target = position at the next one."""
    rng = np.random.default_rng(seed)
    obs_step, obs, lengths, target, truth = [], [], [], [], []
    while len(lengths) < n:
        x = model.initial.copy()
        states = [x]
        for _ in range(STEPS):
            x = model.transition(x, 0, 0.0) + model.noise_factor @ rng.normal(size=2)
            states.append(x)
        kept = np.nonzero(rng.random(STEPS + 1) < KEEP)[0]
        if kept.size < 3:
            continue
        j = int(rng.integers(2, kept.size))  # context = kept[:j], target = kept[j]
        steps = kept[:j]
        obs_step.append(np.pad(steps, (0, STEPS + 1 - j), constant_values=-1))
        values = np.array([states[s][:2] + rng.normal(0, 1.0, 2) for s in steps])
        obs.append(np.pad(values, ((0, STEPS + 1 - j), (0, 0))))
        lengths.append(j)
        target.append(kept[j] if known else -1)
        truth.append(states[kept[j]][:2])
    schedule = TimeGrid(STEPS, np.array(obs_step), np.array(obs), np.array(lengths),
                        np.array(target))
    return schedule, np.array(truth)


def _kalman_logp(model, schedule, truth):
    means, covs = model.posterior(schedule)
    if np.all(schedule.target >= 0):
        logits = np.zeros((len(schedule), 1))
    else:
        logits = gap_log_probs(schedule.last, STEPS, KEEP)
    belief = gaussian_mixture(logits, means, covs, 1e-12)
    return belief.log_prob(torch.as_tensor(truth)).numpy()


def _pf_logp(model, schedule, truth, **options):
    result = run_particle_filter(model, schedule, keep_prob=KEEP, **options)
    belief = gaussian_mixture(result.logits, result.means, result.covs, 1e-12)
    return belief.log_prob(torch.as_tensor(truth)).numpy(), result


@pytest.mark.parametrize("known", [True, False])
@pytest.mark.parametrize("output", ["moments", "particles"])
def test_full_window_is_the_kalman_filter(known, output):
    """With the window reaching t = 0 the linearized part is exact: the Kalman answer."""
    model = _linear_model()
    schedule, truth = _linear_data(model, 30, seed=1, known=known)
    exact = _kalman_logp(model, schedule, truth)
    got, _ = _pf_logp(model, schedule, truth, particles=8, lag=STEPS,
                      rng=np.random.default_rng(0), output=output)
    np.testing.assert_allclose(got, exact, rtol=0, atol=1e-8)


@pytest.mark.parametrize("known", [True, False])
def test_particles_converge_to_the_kalman_answer(known):
    model = _linear_model()
    schedule, truth = _linear_data(model, 40, seed=2, known=known)
    exact = _kalman_logp(model, schedule, truth)
    errors, biases = [], []
    for count in (32, 2048):
        got, result = _pf_logp(model, schedule, truth, particles=count, lag=1,
                               rng=np.random.default_rng(3))
        assert result.ess.mean() > 0.3 * count
        errors.append(np.abs(got - exact).mean())
        biases.append(abs(got.mean() - exact.mean()))
    assert errors[1] < 0.1  # mean |log p error| per target (nats) at 2048 particles
    assert errors[1] < 0.3 * errors[0]  # Monte-Carlo error shrinks as particles grow
    assert biases[1] < 0.03  # the mean log-likelihood: within Monte-Carlo error


def test_particle_mixture_matches_kalman_within_monte_carlo_error():
    model = _linear_model()
    schedule, truth = _linear_data(model, 40, seed=4, known=True)
    exact = _kalman_logp(model, schedule, truth)
    got, _ = _pf_logp(model, schedule, truth, particles=2000, lag=3,
                      rng=np.random.default_rng(5), output="particles", linearize="particle")
    assert abs(got.mean() - exact.mean()) < 0.02


def test_evidence_is_the_kalman_likelihood():
    model = _linear_model()
    schedule, _ = _linear_data(model, 20, seed=6, known=True)
    result = run_particle_filter(model, schedule, particles=4, lag=STEPS,
                                 rng=np.random.default_rng(0))
    np.testing.assert_allclose(result.log_evidence, model.log_evidence(schedule), rtol=0,
                               atol=1e-8)


# --- the vehicle model ------------------------------------------------------------------------
@pytest.mark.parametrize("task,output", [
    (TaskConfig(kind="history"), "moments"),
    (TaskConfig(kind="history"), "particles"),
    (TaskConfig(kind="history", known_time=True), "moments"),
    (TaskConfig(kind="filter"), "particles"),
    (TaskConfig(kind="filter", window=5), "moments"),
])
def test_contract(bimodal_tiny, task, output):
    vehicle = VehicleConfig.bimodal()
    batch = batch_of(bimodal_tiny, task, n=40 if output == "particles" else None)
    pf = ParticleFilter(vehicle, task, particles=32, lag=20, output=output)
    belief = pf.predict(batch)
    b = len(batch)
    assert belief.batch_shape == (b,) and belief.event_shape == (2,)
    logp = belief.log_prob(batch.target.double())
    assert logp.shape == (b,) and torch.isfinite(logp).all()
    samples = belief.sample((5,))
    assert samples.shape == (5, b, 2)
    assert belief.log_prob(samples).shape == (5, b)
    torch.testing.assert_close(belief.mixture_distribution.probs.sum(-1),
                               torch.ones(b, dtype=torch.float64))
    assert pf.last_ess.shape == (b,) and np.all((pf.last_ess >= 1) & (pf.last_ess <= 64 + 1e-9))
    assert pf.last_min_ess.shape == (b,) and np.all(pf.last_min_ess <= 1)
    np.testing.assert_allclose(pf.last_branch_probs.sum(1), 1.0)


def test_temporal_task(unimodal_small):
    vehicle, task = VehicleConfig(), TaskConfig(kind="temporal")
    batch = build_task(unimodal_small, task).batch(torch.arange(50))
    belief = ParticleFilter(vehicle, task, particles=16).predict(batch)
    assert belief.batch_shape == (50,)
    assert torch.isfinite(belief.log_prob(batch.target.double())).all()


def test_gap_weights_in_the_mixture(bimodal_tiny):
    vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="history")
    batch = batch_of(bimodal_tiny, task, n=10)
    pf = ParticleFilter(vehicle, task, particles=16, lag=150)
    probs = pf.predict(batch).mixture_distribution.probs.numpy()
    gaps = gap_log_probs(TimeGrid.from_batch(batch, vehicle, task).last, vehicle.steps,
                         vehicle.keep_prob)
    per_gap = probs.reshape(len(batch), -1, 2).sum(-1)  # components: gap-major, then branch
    np.testing.assert_allclose(per_gap, np.exp(gaps), atol=1e-12)


def test_predict_is_deterministic_and_config_round_trips(bimodal_tiny):
    vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="filter")
    pf = ParticleFilter(vehicle, task, particles=24, lag=10, seed=3)
    again = ParticleFilter.from_config(json.loads(json.dumps(pf.config())))
    assert again.config() == pf.config()
    batch = batch_of(bimodal_tiny, task, n=30)
    target = batch.target.double()
    torch.testing.assert_close(pf.predict(batch).log_prob(target),
                               again.predict(batch).log_prob(target))


def test_convergence_report(bimodal_tiny):
    vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="filter")
    rows = convergence(vehicle, task, batch_of(bimodal_tiny, task, n=20), particles=(16, 32),
                       lag=10)
    assert [r["particles"] for r in rows] == [16, 32]
    assert "change" in rows[1] and math.isfinite(rows[1]["change"])
    assert all(math.isfinite(r["mean_log_prob"]) and r["seconds"] >= 0 for r in rows)


def test_beats_the_ukf_on_the_history_task():
    vehicle, task = VehicleConfig.bimodal(), TaskConfig(kind="history")
    batch = build_task(simulate(vehicle, 40, seed=9), task).batch()
    target = batch.target.double()
    pf = ParticleFilter(vehicle, task, particles=32).predict(batch).log_prob(target)
    ukf = UnscentedFilter(vehicle, task).predict(batch).log_prob(target)
    assert pf.mean() > ukf.mean() + 0.1


def test_the_particle_filter_rejects_the_paper_text_variant():
    with pytest.raises(ValueError, match="published"):
        ParticleFilter(VehicleConfig.bimodal(variant="paper-text"),
                               TaskConfig(kind="filter"))


@pytest.mark.parametrize("options", [{"particles": 1}, {"particles": 2.5}, {"lag": -1},
                                     {"seed": -2}, {"resample_threshold": 1.5},
                                     {"output": "samples"}, {"linearize": "none"},
                                     {"jitter": -1.0}, {"chunk_rows": 0},
                                     {"particles": True}])
def test_bad_options_raise(options):
    with pytest.raises(ValueError):
        ParticleFilter(VehicleConfig.bimodal(), TaskConfig(), **options)


def test_bad_task_raises():
    with pytest.raises(ValueError, match="position"):
        ParticleFilter(VehicleConfig.bimodal(), TaskConfig(target=("v",)))
    with pytest.raises(ValueError, match="steps"):
        run_particle_filter(_linear_model(), TimeGrid(10, np.zeros((1, 1)), np.zeros((1, 1, 2)),
                                                      np.ones(1), np.array([3])),
                            particles=4, lag=1, rng=np.random.default_rng(0))
