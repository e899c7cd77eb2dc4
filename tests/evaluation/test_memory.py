"""Evaluation in bounded memory: every model kind is scored within a stated peak.

Each kind is evaluated in a fresh process (so that its high-water mark is its own) with a
small block budget (``FLOWBELIEF_EVAL_BLOCK_MB``), and the rise of its resident high-water
mark (``VmHWM``) over the imports must stay under ``PEAK_MB``. Before the blocks, the CVAE's
bound at every draw of a 500-context batch held ``[64, 500, 500, hidden]`` activations at
once: about 2 GB here, for a model of 16 hidden units.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from flowbelief import registry
from flowbelief.cli import main
from flowbelief.data import hdf5 as datasets
from flowbelief.evaluation.blocks import BUDGET_ENV, BoundedMixture, blocked_log_prob
from flowbelief.systems.simulate import simulate_system
from flowbelief.vehicle.model import VehicleConfig
from flowbelief.vehicle.simulator import simulate

BUDGET_MB = 16
# the stated peaks (MiB above the imports, with the budget above): the blocked scoring stays
# within about 200; the filters add their own runs over a batch of histories (the particle
# filter's 256 particles per history: about 1.1 GB, the UKF 0.4 to 0.6 GB, for 623 histories).
# The UKF's, measured on 2026-12-24: 0.39-0.60 GB with this module alone (the same at the
# commit before SBC and TARP), but 1.07-1.11 GB inside the whole suite on two workers (three
# runs, CI's included; cause not found yet): stated at 1.5 GB, as the particle filter's.
PEAK_MB = {"flow": 256, "gap-flow": 256, "mdn": 256, "cvae": 256, "ukf": 1536, "pf": 1536,
           "ekf": 256, "cv-kalman": 256, "cv": 256}

TINY = {
    "flow": ["--iterations", "2"],
    "gap-flow": ["--iterations", "2"],
    "mdn": ["--iterations", "2"],
    "cvae": ["--iterations", "2", "--set", "model.options.hidden=16",
             "--set", "model.options.layers=2"],
    "ukf": [],
    "pf": ["--set", "model.options.particles=256"],
    "ekf": ["--task", "filter"],  # a system's filter: on the pendulum's data
    "cv-kalman": [],
    "cv": ["--known-time"],
}

MEASURE = """
import json, sys
import flowbelief.runs.pipeline as pipeline
import flowbelief.models.cvae, flowbelief.models.mdn, flowbelief.models.gap_flow
import flowbelief.filters.particle, flowbelief.filters.ukf, flowbelief.filters.cv_kalman
import flowbelief.filters.constant_velocity, flowbelief.filters.ekf

def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024

start = hwm()
out = pipeline.evaluate_run(sys.argv[1], coverage_contexts=500, kl_draws=1, write=False)
print(json.dumps({"rise_mb": hwm() - start, "n": out["n"], "coverage": out["coverage"]}))
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("memory")
    data = root / "b.h5"
    datasets.save(simulate(VehicleConfig.bimodal(), 600, seed=5), data)
    pendulum = root / "p.h5"
    simulate_system("pendulum", 200, pendulum, every=2)
    runner = CliRunner()
    for kind, args in TINY.items():
        source = pendulum if kind == "ekf" else data
        result = runner.invoke(main, ["train", "--data", str(source), "--model", kind,
                                      "--conditioner", "gru", "--batch-size", "64",
                                      *args, "--out", str(root / kind), "-q"])
        assert result.exit_code == 0, result.output
    return root


def _peak(run: Path) -> dict:
    """The evaluation of ``run`` in its own process: its memory rise and scores."""
    env = {**os.environ, BUDGET_ENV: str(BUDGET_MB), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", MEASURE, str(run)], env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc (Linux)")
def test_every_kind_evaluates_within_the_stated_peak(runs):
    assert set(TINY) == set(registry.names())  # every kind the registry lists
    for kind in TINY:
        measured = _peak(runs / kind)
        assert measured["n"] > 500  # the 500 sampled contexts are one full batch
        assert measured["rise_mb"] < PEAK_MB[kind], (kind, measured)


@pytest.mark.parametrize("shape", [(500, 64, 2), (7, 3, 2), (13, 5, 3)])
@pytest.mark.parametrize("component", ["mvn", "independent"])
def test_bounded_mixture_is_bit_identical(monkeypatch, shape, component):
    """Blocks of draws give the torch mixture's own draws and densities, bit for bit, and
    leave the random stream where one pass would."""
    monkeypatch.setenv(BUDGET_ENV, "0.05")
    b, k, d = shape
    g = torch.Generator().manual_seed(1)
    tril = torch.randn(b, k, d, d, dtype=torch.float64, generator=g).tril()
    tril.diagonal(dim1=-2, dim2=-1).abs_().add_(0.1)
    loc = torch.randn(b, k, d, dtype=torch.float64, generator=g)
    logits = torch.randn(b, k, dtype=torch.float64, generator=g)
    comp = (torch.distributions.MultivariateNormal(loc, scale_tril=tril) if component == "mvn"
            else torch.distributions.Independent(
                torch.distributions.Normal(loc, tril.diagonal(dim1=-2, dim2=-1)), 1))
    mix = torch.distributions.Categorical(logits=logits)
    plain = torch.distributions.MixtureSameFamily(mix, comp)
    bounded = BoundedMixture(mix, comp)
    for n in (500, 37, 3):
        torch.manual_seed(5)
        expected, after = plain.sample((n,)), torch.rand(3)
        torch.manual_seed(5)
        assert torch.equal(bounded.sample((n,)), expected)
        assert torch.equal(torch.rand(3), after)
        assert torch.equal(bounded.log_prob(expected), plain.log_prob(expected))
        assert torch.equal(blocked_log_prob(plain, expected), plain.log_prob(expected))


def test_cvae_bound_in_blocks_is_the_one_pass_bound(monkeypatch):
    """The CVAE's blocked bound and samples equal one pass over all values, bit for bit."""
    import math

    from torch.distributions import Normal

    from flowbelief.models.base import ModelConfig
    from flowbelief.models.cvae import ConditionalVAE

    model = ConditionalVAE(ModelConfig(features=3, target_dim=2,
                                       options={"hidden": 16, "layers": 2}))
    embedding = torch.randn(50, model.head_dim)
    x = torch.randn(37, 50, 2)

    def one_pass(samples: int) -> torch.Tensor:
        emb = embedding.expand(*x.shape[:-1], -1)
        q_loc, q_scale = model.encode((x - model.head_loc) / model.head_scale, emb)
        z = q_loc + q_scale * torch.randn(samples, *q_loc.shape)
        loc, scale = model.decode(z, emb.expand(samples, *emb.shape))
        w = (Normal(loc, scale).log_prob(x).sum(-1) + Normal(0.0, 1.0).log_prob(z).sum(-1)
             - Normal(q_loc, q_scale).log_prob(z).sum(-1))
        return torch.logsumexp(w, 0) - math.log(samples)

    with torch.inference_mode():
        torch.manual_seed(2)
        expected = one_pass(64)
        for budget in ("0.01", "0.3", "1000"):
            monkeypatch.setenv(BUDGET_ENV, budget)
            torch.manual_seed(2)
            assert torch.equal(model.iwae_bound(x, embedding, 64), expected), budget
        belief = model.head_distribution(embedding)
        torch.manual_seed(3)
        z = torch.randn(37, 50, model.latent)
        loc, scale = model.decode(z, embedding.expand(37, -1, -1))
        drawn = loc + scale * torch.randn_like(loc)
        monkeypatch.setenv(BUDGET_ENV, "0.01")
        torch.manual_seed(3)
        assert torch.equal(belief.sample((37,)), drawn)
    assert np.isfinite(expected.numpy()).all()
