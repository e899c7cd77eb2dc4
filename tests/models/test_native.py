"""The compiled kernels compute the fused flow's density pass exactly, gradients included,
and its inverse (sampling) exactly."""

import copy
import math
import os
import shutil
import subprocess
import sys

import pytest
import torch
from conftest import random_flow

from flowbelief.belief import Belief
from flowbelief.models import native
from flowbelief.models.conditioners import ConditionerConfig, build_conditioner
from flowbelief.models.flows import FlowConfig, build_flow
from flowbelief.models.fused import PackedFlow

COMPILER = shutil.which("c++") or shutil.which("g++")


def test_kernels_are_built_where_a_compiler_exists():
    switched_off = os.environ.get("FLOWBELIEF_NATIVE") == "0"
    assert native.available() == (COMPILER is not None and not switched_off)


needs_kernels = pytest.mark.skipif(not native.available(), reason="no C++ compiler")


def _packed(flow, loc, scale, kernels: bool, weights: str) -> PackedFlow:
    """``flow`` packed with the compiled kernels or without them, checking that its
    ``weights`` (``kernel_weights`` or ``inverse_weights``) are there exactly then."""
    if kernels:
        packed = PackedFlow.pack(flow, loc, scale)
        assert getattr(packed, weights) is not None
        return packed
    with native.disabled():
        packed = PackedFlow.pack(flow, loc, scale)
        assert getattr(packed, weights) is None
    return packed


def _pass(flow, c, x, loc, scale, kernels: bool):
    """log_prob and the gradients of a weighted sum of it (context, point, parameters)."""
    flow.zero_grad()
    c = c.clone().requires_grad_()
    x = x.clone().requires_grad_()
    packed = _packed(flow, loc, scale, kernels, "kernel_weights")
    log_prob = packed.distribution(c).log_prob(x)
    weights = torch.linspace(0.1, 1.0, log_prob.numel(), dtype=x.dtype).view_as(log_prob)
    (log_prob * weights).sum().backward()
    return [log_prob.detach(), c.grad, x.grad] + [p.grad.clone() for p in flow.parameters()]


@needs_kernels
@pytest.mark.parametrize("config", [FlowConfig(), FlowConfig(residual_blocks=2),
                                    FlowConfig(residual_blocks=1, hidden=(6,), transforms=3),
                                    FlowConfig(made_input_bound=0.7),
                                    FlowConfig(residual_blocks=2, made_input_bound=0.7),
                                    FlowConfig(made_input_bound=0.0)])
@pytest.mark.parametrize("features", [2, 3])
@pytest.mark.parametrize("batch", [1, 37, 200])
def test_kernels_equal_the_tensor_path_float64(config, features, batch):
    """Batches that leave a partial tile, values and every gradient to rounding."""
    flow = random_flow(config, features, 4, seed=batch)
    c = torch.randn(batch, 4, dtype=torch.float64)
    x = torch.randn(batch, features, dtype=torch.float64)
    loc = torch.linspace(-1.0, 1.0, features, dtype=torch.float64)
    scale = torch.linspace(0.5, 2.0, features, dtype=torch.float64)
    ours, tensors = (_pass(flow, c, x, loc, scale, kernels) for kernels in (True, False))
    for a, b in zip(ours, tensors, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-11)


@needs_kernels
@pytest.mark.parametrize("hidden", [(4,), (16,)])  # the published MADE's width, the default
@pytest.mark.parametrize("residual", [0, 2])
def test_kernels_equal_the_tensor_path_float32_on_several_threads(residual, hidden):
    """A batch large enough to be split across threads, in the training dtype: the kernels'
    float32 results are as close to the float64 ones as the tensor path's float32 results,
    or within float32's rounding of a sum of that many terms (a parameter's gradient sums
    8,197 terms: the kernels' tiles add them in a CPU-dependent order, -march=native, whose
    rounding grows as sqrt(terms) * eps; on an AMD EPYC it reached 1.2e-6 of the largest)."""
    flow = random_flow(FlowConfig(hidden=hidden, residual_blocks=residual), 2, 4, seed=5)
    batch = 2 * 64 * 64 + 5  # two threads' worth of tiles, and a partial one
    c, x = torch.randn(batch, 4, dtype=torch.float64), torch.randn(batch, 2, dtype=torch.float64)
    exact = _pass(copy.deepcopy(flow), c, x, None, None, False)
    flow, c, x = flow.float(), c.float(), x.float()
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        ours, tensors = (_pass(flow, c, x, None, None, k) for k in (True, False))
        again = _pass(flow, c, x, None, None, True)
    finally:
        torch.set_num_threads(threads)
    for a, b, e in zip(ours, tensors, exact, strict=True):
        if hidden == (4,):  # the published size: the two float32 paths agree closely
            torch.testing.assert_close(a, b, rtol=2e-4, atol=2e-4)
        ours_error = (a.double() - e).abs().max()
        tensor_error = (b.double() - e).abs().max()
        rounding = math.sqrt(batch) * torch.finfo(torch.float32).eps * e.abs().max()
        assert ours_error <= 2 * tensor_error + rounding + 1e-7
    for a, b in zip(ours, again, strict=True):  # deterministic at a fixed thread count
        assert torch.equal(a, b)


@needs_kernels
@pytest.mark.parametrize("residual", [0, 2])
def test_kernels_broadcast_one_context_and_many_points_per_context(residual):
    flow = random_flow(FlowConfig(residual_blocks=residual), 2, 3, seed=7)
    with torch.no_grad():
        for context, points in ((torch.randn(1, 3), (500, 2)), (torch.randn(1, 3), (40, 1, 2)),
                                (torch.randn(6, 3), (9, 6, 2))):
            context = context.double()
            x = torch.randn(points, dtype=torch.float64)
            ours = PackedFlow.pack(flow).distribution(context).log_prob(x)
            with native.disabled():
                tensors = PackedFlow.pack(flow).distribution(context).log_prob(x)
            assert ours.shape == x.shape[:-1]
            torch.testing.assert_close(ours, tensors, rtol=1e-12, atol=1e-12)


@needs_kernels
def test_log_prob_gradient_in_the_point_matches_finite_differences():
    flow = random_flow(FlowConfig(residual_blocks=2), 2, 3, seed=8)
    c = torch.randn(1, 3, dtype=torch.float64)
    packed = PackedFlow.pack(flow)
    x = torch.randn(1, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: packed.distribution(c).log_prob(v), (x,))


@pytest.fixture
def inverse_calls(monkeypatch):
    """The inputs ``z`` of every call of the compiled inverse (so a test knows it ran)."""
    calls = []
    kernel = native.affine_flow_inverse

    def counted(z, *args):
        calls.append(z)
        return kernel(z, *args)

    monkeypatch.setattr(native, "affine_flow_inverse", counted)
    return calls


def _tame_flow(config: FlowConfig, features: int, seed: int):
    """A float64 flow with every parameter moved off its initialization, by less than
    ``random_flow`` moves them: ``random_flow``'s flows can map data points to 1e9 and beyond,
    where rounding alone separates any two implementations of the inverse; these stay
    within about 40 (measured over 80 seeds and sizes)."""
    torch.manual_seed(seed)
    flow = build_flow(config, features, 4).double()
    with torch.no_grad():
        for p in flow.parameters():
            p.add_(0.03 * torch.randn_like(p))
    return flow


def _inverse(flow, c, z, loc, scale, kernels: bool):
    """The fused flow's inverse of ``z`` (and the forward map back) with or without the
    kernels, as ``sample`` runs it (no gradients)."""
    with torch.no_grad():
        packed = _packed(flow, loc, scale, kernels, "inverse_weights")
        transform = packed.distribution(c).transform
        x = transform.inv(z)
        return x, transform(x)


@needs_kernels
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("bound", [5.0, 0.7, 0.0])
@pytest.mark.parametrize("residual", [0, 2])
@pytest.mark.parametrize("features", [2, 3])
@pytest.mark.parametrize("shape", [(100, 1), (7, 5), (30, 9), (1, 70)])  # [N, B]
def test_inverse_kernel_equals_the_tensor_path(inverse_calls, shape, features, residual,
                                               dtype, bound):
    """``[N, B, D]`` draws for ``B`` contexts (partial tiles, contexts across tiles): the
    kernel's inverse equals the tensor path's to rounding, and the forward map inverts it."""
    flow = _tame_flow(FlowConfig(residual_blocks=residual, made_input_bound=bound), features,
                      seed=features).to(dtype)
    c = torch.randn(shape[1], 4, dtype=dtype)
    loc = torch.linspace(-1.0, 1.0, features, dtype=dtype)
    scale = torch.linspace(0.5, 2.0, features, dtype=dtype)
    with torch.no_grad():  # latent points of data points, in the flow's range
        z = PackedFlow.pack(flow, loc, scale).distribution(c).transform(
            torch.randn(*shape, features, dtype=dtype))
    (ours, back), (tensors, _) = (_inverse(flow, c, z, loc, scale, k) for k in (True, False))
    assert len(inverse_calls) == 1 and inverse_calls[0].shape == (z.numel() // features,
                                                                  features)
    assert ours.shape == tensors.shape == z.shape
    if dtype == torch.float64:
        torch.testing.assert_close(ours, tensors, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(back, z, rtol=1e-9, atol=1e-9)
    else:
        size = float(tensors.abs().max())
        torch.testing.assert_close(ours, tensors, rtol=1e-5, atol=1e-5 * size)
        torch.testing.assert_close(back, z, rtol=1e-4, atol=1e-4 * float(z.abs().max()))


@needs_kernels
def test_inverse_kernel_would_catch_a_wrong_inverse(inverse_calls):
    """The comparison above is not vacuous: a perturbed flow's kernel inverse differs."""
    flow = _tame_flow(FlowConfig(residual_blocks=2), 2, seed=3)
    c, z = torch.randn(3, 4, dtype=torch.float64), torch.randn(5, 3, 2, dtype=torch.float64)
    ours, _ = _inverse(flow, c, z, None, None, True)
    with torch.no_grad():
        flow.transform.transforms[-1].hyper.output.bias.add_(1e-6)
    perturbed, _ = _inverse(flow, c, z, None, None, True)
    assert len(inverse_calls) == 2
    assert (ours - perturbed).abs().max() > 1e-8


@needs_kernels
def test_inverse_kernel_runs_only_where_no_gradient_is_recorded(inverse_calls):
    flow = _tame_flow(FlowConfig(), 2, seed=4)
    c = torch.randn(2, 4, dtype=torch.float64, requires_grad=True)
    dist = PackedFlow.pack(flow).distribution(c)
    draws = dist.rsample((6,))  # autograd records: the tensor path, gradients flow
    draws.sum().backward()
    assert not inverse_calls and c.grad is not None
    assert dist.sample((6,)).shape == (6, 2, 2)
    assert len(inverse_calls) == 1


@needs_kernels
@pytest.mark.parametrize("residual", [0, 2])
def test_seeded_samples_are_the_same_with_and_without_kernels(inverse_calls, residual):
    flow = _tame_flow(FlowConfig(residual_blocks=residual), 2, seed=6)
    c = torch.randn(3, 4, dtype=torch.float64)
    loc, scale = torch.tensor([1.0, -2.0]).double(), torch.tensor([0.5, 3.0]).double()
    with torch.no_grad():
        ours = Belief(PackedFlow.pack(flow, loc, scale).distribution(c)).sample(100, seed=11)
        assert len(inverse_calls) == 1
        with native.disabled():
            tensors = Belief(PackedFlow.pack(flow, loc, scale).distribution(c)).sample(
                100, seed=11)
        assert len(inverse_calls) == 1
    assert ours.shape == (100, 3, 2)
    torch.testing.assert_close(ours, tensors, rtol=1e-10, atol=1e-10)


def test_unsupported_flows_take_the_tensor_path():
    wide = build_flow(FlowConfig(hidden=(4, 4)), 2, 3)   # two hidden layers: not covered
    assert PackedFlow.pack(wide).kernel_weights is None
    large = build_flow(FlowConfig(residual_blocks=2, hidden=(64,)), 2, 3)
    assert PackedFlow.pack(large).kernel_weights is None


def _probe(env: dict) -> subprocess.CompletedProcess:
    code = ("import logging, torch; logging.basicConfig();"
            "from flowbelief.models import native;"
            "from flowbelief.models.flows import FlowConfig, build_flow;"
            "from flowbelief.models.fused import PackedFlow;"
            "f = build_flow(FlowConfig(), 2, 3); c = torch.randn(4, 3); x = torch.randn(4, 2);"
            "print(native.available(), PackedFlow.pack(f).distribution(c).log_prob(x).shape)")
    return subprocess.run([sys.executable, "-c", code], env={**os.environ, **env},
                          capture_output=True, text=True, timeout=120)


def test_switched_off_or_without_a_compiler_everything_still_works(tmp_path):
    off = _probe({"FLOWBELIEF_NATIVE": "0", "FLOWBELIEF_CACHE": str(tmp_path / "a")})
    assert off.returncode == 0, off.stderr
    assert off.stdout.split()[0] == "False"
    broken = _probe({"CXX": "/bin/false", "FLOWBELIEF_NATIVE": "1",
                     "FLOWBELIEF_CACHE": str(tmp_path / "b")})
    assert broken.returncode == 0, broken.stderr
    assert broken.stdout.split()[0] == "False"
    assert "could not build the compiled kernels" in broken.stderr
    assert not list((tmp_path / "b").glob("*.so"))  # no half-written library left behind


@needs_kernels
def test_the_library_is_built_once_into_the_cache(tmp_path):
    first = _probe({"FLOWBELIEF_CACHE": str(tmp_path)})
    assert first.returncode == 0, first.stderr
    assert first.stdout.split()[0] == "True"
    built = list(tmp_path.glob("kernels-*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    second = _probe({"FLOWBELIEF_CACHE": str(tmp_path)})
    assert second.stdout.split()[0] == "True"
    assert built[0].stat().st_mtime_ns == stamp
    assert [p.name for p in tmp_path.iterdir()] == [built[0].name]  # no temporary files


def _recurrent_pass(conditioner, context, lengths, kernels: bool):
    conditioner.zero_grad()
    if kernels:
        assert conditioner.uses_kernels(context, lengths)
        embedding = conditioner(context, lengths)
    else:
        with native.disabled():
            embedding = conditioner(context, lengths)
    weights = torch.linspace(-1.0, 1.0, embedding.numel(), dtype=embedding.dtype)
    (embedding * weights.view_as(embedding)).sum().backward()
    return [embedding.detach()] + [p.grad.clone() for p in conditioner.parameters()]


@needs_kernels
@pytest.mark.parametrize("kind", ["rnn", "gru", "lstm"])
@pytest.mark.parametrize("batch", [1, 37, 300])
def test_recurrent_kernels_equal_pytorch_float64(kind, batch):
    """Rows of every length up to the padded size, garbage in the padding: the embedding
    and every parameter's gradient equal PyTorch's own net to rounding."""
    torch.manual_seed(batch)
    conditioner = build_conditioner(ConditionerConfig(kind=kind), 3).double()
    with torch.no_grad():
        for p in conditioner.parameters():
            p.add_(0.3 * torch.randn_like(p))
    steps = 23
    lengths = torch.randint(1, steps + 1, (batch,))
    lengths[0] = steps
    context = torch.randn(batch, steps, 3, dtype=torch.float64)
    padding = torch.arange(steps)[None] >= lengths[:, None]
    context[padding] = 1e3  # never read: the results must not change
    ours, pytorch = (_recurrent_pass(conditioner, context, lengths, k) for k in (True, False))
    for a, b in zip(ours, pytorch, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-11)


@needs_kernels
@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_recurrent_kernels_float32_on_several_threads(kind):
    torch.manual_seed(3)
    conditioner = build_conditioner(ConditionerConfig(kind=kind, hidden=6), 3)
    batch, steps = 2 * 64 * 64 + 3, 40  # two threads' worth of tiles, and a partial one
    lengths = torch.randint(1, steps + 1, (batch,))
    context = torch.randn(batch, steps, 3)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        ours, pytorch = (_recurrent_pass(conditioner, context, lengths, k) for k in (True, False))
        again = _recurrent_pass(conditioner, context, lengths, True)
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(ours, pytorch, strict=True):  # float32 sums over 40,000 steps
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(b.abs().max()))
    for a, b in zip(ours, again, strict=True):
        assert torch.equal(a, b)


def test_recurrent_nets_outside_the_kernels_take_pytorchs_path():
    lengths = torch.tensor([3, 1])
    context = torch.randn(2, 3, 3, requires_grad=True)  # a gradient in the inputs
    conditioner = build_conditioner(ConditionerConfig(kind="lstm"), 3)
    assert not conditioner.uses_kernels(context, lengths)
    conditioner(context, lengths).sum().backward()
    assert context.grad is not None and context.grad[1, 1:].abs().sum() == 0
    deep = build_conditioner(ConditionerConfig(kind="gru", layers=2), 3)
    assert not deep.uses_kernels(context.detach(), lengths)
