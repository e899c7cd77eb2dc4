"""Properties of the conditional flows, for every conditioner and transform family."""

import io

import numpy as np
import pytest
import torch

from flowbelief.models.base import FlowModel, InputError, ModelConfig
from flowbelief.models.conditioners import ConditionerConfig
from flowbelief.models.flows import FlowConfig

SMALL_TRANSFORMER = dict(d_model=16, heads=2, encoder_layers=1, decoder_layers=1, ff=32,
                         embedding=4)
SMALL = dict(hidden=4, embedding=4)  # the published recurrent sizes: small, fast models
CONDITIONERS = {
    "identity": ConditionerConfig(kind="identity"),
    "mlp": ConditionerConfig(kind="mlp", hidden=8, embedding=4, mlp_steps=3),
    "rnn": ConditionerConfig(kind="rnn", **SMALL),
    "gru": ConditionerConfig(kind="gru", layers=2, **SMALL),
    "lstm": ConditionerConfig(kind="lstm", **SMALL),
    "transformer": ConditionerConfig(kind="transformer", **SMALL_TRANSFORMER),
    "transformer-last": ConditionerConfig(kind="transformer", readout="last",
                                          encoding="position", **SMALL_TRANSFORMER),
    "transformer-encdec": ConditionerConfig(kind="transformer-encdec", **SMALL_TRANSFORMER),
}
FAMILIES = {
    "maf": FlowConfig(transforms=3, hidden=(4,)),
    "maf-residual": FlowConfig(transforms=3, hidden=(4,), residual_blocks=2),
    "maf-student": FlowConfig(transforms=3, hidden=(4,), base_df=5.0),  # t base, heavy tails
    "maf-unbounded": FlowConfig(transforms=3, hidden=(4,), made_input_bound=0.0),  # older
    "nsf": FlowConfig(family="nsf", transforms=2, hidden=(8,)),
    "unaf": FlowConfig(family="unaf", transforms=2, hidden=(8,), signal=4, signal_hidden=(8,)),
}


def make_model(conditioner="lstm", family="maf", target_dim=2, query_dim=0, features=3,
               perturb=0.3):
    torch.manual_seed(1)
    model = FlowModel(ModelConfig(features, target_dim, query_dim, CONDITIONERS[conditioner],
                                    FAMILIES[family])).double().eval()
    # perturb every parameter so that no block sits at its identity initialization
    with torch.no_grad():
        for p in model.parameters():
            p.add_(perturb * torch.randn_like(p))
    return model


def histories(batch=4, steps=6, features=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    ctx = torch.randn(batch, steps, features, generator=g, dtype=torch.float64)
    ctx[..., -1] = torch.arange(steps, dtype=torch.float64) * 0.5 + torch.rand(batch, 1,
                                                                                generator=g)
    lengths = torch.randint(1, steps + 1, (batch,), generator=g)
    lengths[0] = steps
    return ctx, lengths


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("conditioner", CONDITIONERS)
def test_invertible(conditioner, family):
    # UNAF's inverse is a bisection on [-10, 10] (zuko): exact only to its tolerance and only
    # for latents inside the image of that interval, which a wild random model can shrink
    model = make_model(conditioner, family, perturb=0.05 if family == "unaf" else 0.3)
    ctx, lengths = histories()
    dist = model(ctx, lengths)
    x = torch.randn(5, 4, 2, dtype=torch.float64)
    atol = 1e-4 if family == "unaf" else 1e-8
    z = dist.transform(x)
    assert torch.allclose(dist.transform.inv(z), x, atol=atol)
    z2 = torch.randn(5, 4, 2, dtype=torch.float64)
    assert torch.allclose(dist.transform(dist.transform.inv(z2)), z2, atol=atol)


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("target_dim", [1, 2, 3])
def test_log_det_matches_autograd_jacobian(family, target_dim):
    model = make_model("gru", family, target_dim=target_dim)
    ctx, lengths = histories(batch=3)
    dist = model(ctx, lengths)
    for b in range(3):
        x = torch.randn(target_dim, dtype=torch.float64)
        full = torch.zeros(3, target_dim, dtype=torch.float64)

        def f(v, b=b, full=full):
            batch = full.clone()
            batch[b] = v
            return dist.transform(batch)[b]

        jac = torch.autograd.functional.jacobian(f, x)
        batch = full.clone()
        batch[b] = x
        _, ladj = dist.transform.call_and_ladj(batch)
        assert torch.allclose(ladj[b], torch.linalg.slogdet(jac).logabsdet, atol=1e-8)


@pytest.mark.parametrize("family", FAMILIES)
def test_density_integrates_to_one(family):
    model = make_model("lstm", family, perturb=0.05 if family == "unaf" else 0.3)
    ctx, lengths = histories(batch=3)
    belief = model.belief(ctx, lengths, samples=2000)
    for b in range(3):
        x, y = belief.bounds(b, margin=1.5)
        xs, ys, logp = belief.grid(x, y, n=150 if family == "unaf" else 300, index=b)
        mass = np.exp(logp).sum() * (xs[1] - xs[0]) * (ys[1] - ys[0])
        assert mass == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("family", FAMILIES)
def test_samples_agree_with_log_prob(family):
    """Box probabilities from the integrated density match the fraction of samples."""
    model = make_model("rnn", family, perturb=0.05 if family == "unaf" else 0.3)
    ctx, lengths = histories(batch=1)
    belief = model.belief(ctx, lengths, single=True, samples=2000)
    (x0, x1), (y0, y1) = belief.bounds(margin=1.0)
    # the t base's random model is peakier: a finer grid integrates it as well
    cells = {"unaf": 150, "maf-student": 1000}.get(family, 300)
    xs, ys, logp = belief.grid((x0, x1), (y0, y1), n=cells)
    density = np.exp(logp) * (xs[1] - xs[0]) * (ys[1] - ys[0])
    samples = belief.sample(20_000, seed=3).numpy()
    mx, my = np.median(samples, axis=0)
    for in_x, in_y in [(xs < mx, ys < my), (xs >= mx, ys < my), (xs < mx, ys >= my)]:
        predicted = density[np.ix_(in_y, in_x)].sum()
        sx = samples[:, 0] < mx if in_x[0] else samples[:, 0] >= mx
        sy = samples[:, 1] < my if in_y[0] else samples[:, 1] >= my
        observed = np.mean(sx & sy)
        se = np.sqrt(predicted * (1 - predicted) / len(samples))
        # UNAF's map is a 32-point Gauss-Legendre quadrature of the integrand whose log is the
        # log-determinant, so samples and density agree only to quadrature accuracy (about
        # 0.02 in probability on this deliberately wild random model); MAF and NSF are exact.
        slack = 0.03 if family == "unaf" else 0.005
        assert abs(observed - predicted) < 4 * se + slack


@pytest.mark.parametrize("conditioner", CONDITIONERS)
def test_batch_equals_one_at_a_time_and_padding_is_ignored(conditioner):
    model = make_model(conditioner)
    ctx, lengths = histories(batch=5, steps=7)
    target = torch.randn(5, 2, dtype=torch.float64)
    batched = model(ctx, lengths).log_prob(target)
    garbage = ctx.clone()
    for b in range(5):
        garbage[b, lengths[b]:] = 1e3 * torch.randn_like(garbage[b, lengths[b]:])
    assert torch.allclose(model(garbage, lengths).log_prob(target), batched, atol=1e-9)
    for b in range(5):
        one = model(ctx[b:b + 1, : lengths[b]], lengths[b:b + 1]).log_prob(target[b:b + 1])
        assert torch.allclose(one, batched[b:b + 1], atol=1e-9)


@pytest.mark.parametrize("conditioner", ["rnn", "lstm", "transformer"])
def test_causal_later_observations_do_not_change_earlier_belief(conditioner):
    model = make_model(conditioner)
    ctx, _ = histories(batch=1, steps=8)
    target = torch.randn(1, 2, dtype=torch.float64)
    short = model(ctx[:, :4], torch.tensor([4])).log_prob(target)
    longer_ctx = ctx.clone()
    longer_ctx[:, 4:] += 5.0
    same = model(longer_ctx, torch.tensor([4])).log_prob(target)
    assert torch.allclose(short, same, atol=1e-10)


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("conditioner", CONDITIONERS)
def test_every_parameter_gets_a_gradient(conditioner, family):
    model = make_model(conditioner, family, query_dim=1).train()
    # 32 contexts: with fewer, a perturbed random model can have a ReLU layer dead for the
    # whole batch (the residual MADE's inner layer did at 8)
    ctx, lengths = histories(batch=32)
    query = torch.rand(32, 1, dtype=torch.float64)
    loss = -model(ctx, lengths, query).log_prob(torch.randn(32, 2, dtype=torch.float64)).mean()
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.any()]
    # The published decoder's first self-attention sees one constant zero token, so its
    # input projection weight gets an exactly zero gradient: dead by design, not a bug here.
    dead = {"conditioner.transformer.decoder.layers.0.self_attn.in_proj_weight"}
    assert set(missing) <= (dead if conditioner == "transformer-encdec" else set())


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("conditioner", ["identity", "lstm", "transformer-encdec"])
def test_save_and_reload_identical(conditioner, family):
    model = make_model(conditioner, family)
    buffer = io.BytesIO()
    torch.save(model.checkpoint(), buffer)
    buffer.seek(0)
    back = FlowModel.from_checkpoint(torch.load(buffer, weights_only=True)).double().eval()
    ctx, lengths = histories()
    target = torch.randn(4, 2, dtype=torch.float64)
    assert torch.equal(model(ctx, lengths).log_prob(target),
                       back(ctx, lengths).log_prob(target))


def test_physical_units_and_standardized_conversion():
    """Standardization is an affine bijection inside the model: the densities differ by
    exactly sum(log scale)."""
    from flowbelief.data.tasks import Standardizer

    s = Standardizer(np.array([10.0, -5.0]), np.array([18.6, 15.7]), np.zeros(3), np.ones(3),
                     np.zeros(0), np.ones(0))
    torch.manual_seed(0)
    model = FlowModel(ModelConfig(3, 2, 0, CONDITIONERS["lstm"], FAMILIES["maf"]), s).double()
    ctx, lengths = histories()
    u = torch.randn(4, 2, dtype=torch.float64)
    x = u * model.target_scale + model.target_loc
    physical = model(ctx, lengths).log_prob(x)
    standardized = model.flow(model.embed(ctx, lengths)).log_prob(u)
    assert torch.allclose(physical + model.standardized_offset(), standardized, atol=1e-6)


def test_bad_input_raises_clear_errors():
    model = make_model("lstm")
    ctx, lengths = histories()
    cases = [
        (ctx[..., :2], lengths, None, "features"),
        (ctx[0], lengths, None, r"\[B, T, F\]"),
        (ctx.masked_fill(torch.zeros_like(ctx, dtype=bool).index_fill(1, torch.tensor([0]), 1),
                         float("nan")), lengths, None, "NaN"),
        (ctx.clone().fill_(float("inf")), lengths, None, "infinite"),
        (ctx, torch.tensor([0, 1, 1, 1]), None, "empty"),
        (ctx.flip(1), torch.full((4,), 6), None, "increase"),
        (ctx, lengths, torch.zeros(4, 1), "no query"),
        (ctx, lengths[:2], None, "lengths"),
    ]
    for c, l, q, message in cases:
        with pytest.raises(InputError, match=message):
            model.belief(c, l, q)
    with pytest.raises(InputError, match="query"):
        make_model("lstm", query_dim=1).belief(ctx, lengths)


def test_belief_shapes_and_determinism():
    model = make_model("gru")
    ctx, lengths = histories()
    belief = model.belief(ctx, lengths)
    assert belief.sample(7).shape == (7, 4, 2)
    assert belief.log_prob(torch.zeros(9, 1, 2)).shape == (9, 4)  # 9 points, every context
    assert belief.log_prob(torch.zeros(4, 2)).shape == (4,)  # one point per context
    assert belief.mean.shape == (4, 2) and belief.cov.shape == (4, 2, 2)
    assert torch.equal(belief.sample(10, seed=5), belief.sample(10, seed=5))
    single = model.belief(ctx[:1], lengths[:1], single=True)
    assert single.sample(3).shape == (3, 2) and single.mean.shape == (2,)
    assert single.hpd_threshold(0.9).shape == ()
    with pytest.raises(ValueError, match="probability level"):
        single.hpd_threshold(1.5)
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 2\].*got \[3, 5\]"):
        single.log_prob(torch.zeros(3, 5))
    with pytest.raises(ValueError, match=r"shape \[9, 2\] does not broadcast.*batch shape \[4\]"):
        belief.log_prob(torch.zeros(9, 2))


def test_residual_made_is_nflows_made():
    """The published MADE: nflows' own, weight for weight, and its ~2,200-parameter size."""
    made = pytest.importorskip("nflows.transforms.made")
    from flowbelief.models.flows import ResidualMADE

    torch.manual_seed(0)
    for features, hidden in [(2, 4), (3, 5)]:
        reference = made.MADE(features=features, hidden_features=hidden, context_features=4,
                              num_blocks=2, output_multiplier=2).double()
        ours = ResidualMADE(torch.arange(features), 4, hidden, 2, 2).double()
        pairs = [(ours.input, reference.initial_layer), (ours.context, reference.context_layer),
                 (ours.output, reference.final_layer)]
        for block, theirs in zip(ours.blocks, reference.blocks, strict=True):
            pairs += [(block["first"], theirs.linear_layers[0]),
                      (block["second"], theirs.linear_layers[1]),
                      (block["context"], theirs.context_layer)]
        with torch.no_grad():
            for mine, theirs in pairs:
                mine.weight.copy_(theirs.weight)
                mine.bias.copy_(theirs.bias)
        x = torch.randn(6, features, dtype=torch.float64)
        c = torch.randn(6, 4, dtype=torch.float64)
        assert torch.allclose(ours(torch.cat([x, c], -1)), reference(x, c), atol=1e-12)
        assert sum(p.numel() for p in ours.parameters()) == \
            sum(p.numel() for p in reference.parameters())
    # the published size: 10 blocks of it with an LSTM conditioner, about 2,200 parameters
    model = FlowModel(ModelConfig(3, 2, 0, CONDITIONERS["lstm"],
                                    FlowConfig(hidden=(4,), residual_blocks=2)))
    assert 2_100 <= sum(p.numel() for p in model.parameters()) <= 2_300


@pytest.mark.parametrize("key,value", [("made_input_bound", -1.0), ("made_input_bound", True),
                                       ("max_block_log_scale", 0.0),
                                       ("max_block_log_scale", float("inf")),
                                       ("base_df", float("nan")), ("base_df", "5")])
def test_bad_bounds_are_named(key, value):
    with pytest.raises(ValueError, match=key):
        FlowConfig(**{key: value})
