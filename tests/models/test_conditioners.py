"""Conditioners: the prefix-sharing path gives the plain forward's result, and gradients."""

import pytest
import torch

from flowbelief.models import native
from flowbelief.models.conditioners import ConditionerConfig, build_conditioner

SMALL_TRANSFORMER = dict(d_model=16, heads=2, encoder_layers=1, decoder_layers=1, ff=32,
                         dropout=0.0, encoding_dropout=0.0)
CONFIGS = {
    "rnn": ConditionerConfig(kind="rnn"),
    "gru-2-layers": ConditionerConfig(kind="gru", layers=2, hidden=5),
    "lstm": ConditionerConfig(kind="lstm"),
    "transformer": ConditionerConfig(kind="transformer", **SMALL_TRANSFORMER),
    "mlp": ConditionerConfig(kind="mlp", hidden=8, mlp_steps=3),
    "gru-step-mlp": ConditionerConfig(kind="gru", hidden=5, step_encoder="mlp", step_width=6),
}


def nested_batch(sequences=3, steps=9, per_sequence=6, seed=0):
    """Rows that are prefixes of a few random sequences, shuffled, with garbage padding."""
    g = torch.Generator().manual_seed(seed)
    full = torch.randn(sequences, steps, 3, generator=g, dtype=torch.float64)
    rows, lengths, ids = [], [], []
    for s in range(sequences):
        for length in torch.randint(1, steps + 1, (per_sequence,), generator=g).tolist():
            row = full[s].clone()
            row[length:] = 1e3 * torch.randn(steps - length, 3, generator=g,
                                             dtype=torch.float64)
            rows.append(row)
            lengths.append(length)
            ids.append(10 * s + 7)  # any ids will do
    order = torch.randperm(len(rows), generator=g)
    return (torch.stack(rows)[order], torch.tensor(lengths)[order], torch.tensor(ids)[order])


@pytest.mark.parametrize("name", CONFIGS)
def test_prefix_path_equals_forward_with_gradients(name):
    torch.manual_seed(0)
    net = build_conditioner(CONFIGS[name], 3).double()
    context, lengths, sequence = nested_batch()
    plain = net(context, lengths)
    plain.square().sum().backward()
    expected = {n: p.grad.clone() for n, p in net.named_parameters()}
    net.zero_grad()
    shared = net.forward_prefixes(context, lengths, sequence)
    assert torch.allclose(shared, plain, atol=1e-12)
    shared.square().sum().backward()
    for n, p in net.named_parameters():
        assert torch.allclose(p.grad, expected[n], atol=1e-10), n


def test_prefix_path_runs_once_per_sequence():
    net = build_conditioner(CONFIGS["lstm"], 3).double()
    context, lengths, sequence = nested_batch(sequences=2, per_sequence=8)
    seen = []
    net.net.register_forward_hook(lambda module, args, out: seen.append(args[0].shape[0]))
    net.forward_prefixes(context, lengths, sequence)
    assert seen == [2]  # one row per sequence, not 16


def test_little_sharing_falls_back_to_forward():
    net = build_conditioner(CONFIGS["gru-2-layers"], 3).double()
    context, lengths, _ = nested_batch()
    distinct = torch.arange(len(lengths))
    seen = []
    net.net.register_forward_hook(lambda module, args, out: seen.append(args[0].shape[0]))
    out = net.forward_prefixes(context, lengths, distinct)
    assert seen == [len(lengths)]
    assert torch.allclose(out, net(context, lengths), atol=0)
    empty = net.forward_prefixes(context[:0], lengths[:0], distinct[:0])
    assert empty.shape == (0, net.embedding_dim)


def test_model_predict_uses_the_batch_sequences():
    from flowbelief.data.tasks import Batch
    from flowbelief.models.base import FlowModel, ModelConfig

    torch.manual_seed(0)
    model = FlowModel(ModelConfig(3, 2, 0, CONFIGS["lstm"])).double().eval()
    context, lengths, sequence = nested_batch(sequences=2, per_sequence=10)
    target = torch.randn(len(lengths), 2, dtype=torch.float64)
    seen = []
    model.conditioner.net.register_forward_hook(
        lambda module, args, out: seen.append(args[0].shape[0]))
    shared = model.predict(Batch(context, lengths, None, target, sequence)).log_prob(target)
    assert seen == [2]  # once per sequence
    with native.disabled():
        torch_plain = model.predict(Batch(context, lengths, None, target)).log_prob(target)
    assert seen == [2, len(lengths)]  # once over every row
    plain = model.predict(Batch(context, lengths, None, target)).log_prob(target)
    # with the compiled kernels (flowbelief.models.native) every row runs there, not in the net
    assert seen == [2, len(lengths)] + ([] if native.available() else [len(lengths)])
    assert torch.allclose(shared, plain, atol=1e-12)
    assert torch.allclose(torch_plain, plain, atol=1e-12)


def test_the_encoder_decoder_transformer_is_torchs_without_the_nested_tensor_path():
    """Its encoder is built as nn.Transformer builds its own (the same seed gives the same
    weights, under the same names, so earlier checkpoints load), and padded batches at
    inference take the dense path: the same embeddings, no prototype warning."""
    import warnings

    from torch import nn

    config = ConditionerConfig(kind="transformer-encdec", **SMALL_TRANSFORMER)
    torch.manual_seed(3)
    net = build_conditioner(config, 3)
    torch.manual_seed(3)
    nn.Linear(3, config.d_model)  # the embedding is built first
    reference = nn.Transformer(d_model=16, nhead=2, num_encoder_layers=1, num_decoder_layers=1,
                               dim_feedforward=32, dropout=0.0, batch_first=True)
    mine, theirs = net.transformer.state_dict(), reference.state_dict()
    assert list(mine) == list(theirs)
    assert all(torch.equal(mine[k], theirs[k]) for k in mine)
    net.eval()
    context, lengths, _ = nested_batch()
    context = context.float()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with torch.no_grad():
            padded = net(context, lengths)
    one_by_one = torch.cat([net(context[i:i + 1, :lengths[i]], lengths[i:i + 1])
                            for i in range(len(lengths))])
    torch.testing.assert_close(padded, one_by_one, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", ["transformer", "transformer-encdec"])
def test_bfloat16_transformers_embed_in_float32_close_to_float32(kind):
    """precision = bfloat16 runs the Transformer's layers under autocast: the embedding and
    its gradients come out in float32, within bfloat16's rounding of the float32 ones."""
    torch.manual_seed(0)
    exact = build_conditioner(ConditionerConfig(kind=kind, d_model=16, heads=2, ff=32,
                                                dropout=0.0, encoding_dropout=0.0), 3)
    fast = build_conditioner(ConditionerConfig(kind=kind, d_model=16, heads=2, ff=32,
                                               dropout=0.0, encoding_dropout=0.0,
                                               precision="bfloat16"), 3)
    fast.load_state_dict(exact.state_dict())
    context, lengths = torch.randn(64, 5, 3), torch.randint(1, 6, (64,))
    ours, theirs = fast(context, lengths), exact(context, lengths)
    assert ours.dtype == torch.float32
    error = (ours - theirs).abs().max() / theirs.abs().max()
    assert 0 < error < 0.05, error  # rounded as bfloat16 (8 bits of mantissa), not more
    ours.sum().backward()
    grads = [p.grad for p in fast.parameters() if p.grad is not None]
    assert grads and all(g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)


def test_precision_is_checked_and_kept_only_for_transformers():
    from flowbelief.models.conditioners import CONDITIONER_OPTIONS

    with pytest.raises(ValueError, match="precision must be one of"):
        ConditionerConfig(kind="transformer", precision="float16")
    assert "precision" in CONDITIONER_OPTIONS["transformer-encdec"]
    assert "precision" not in CONDITIONER_OPTIONS["lstm"]


def test_the_ring_encoder_reads_a_turned_scan_as_turned():
    """Circular convolutions: a scan turned by two beams (the stride) gives the same
    convolution outputs, turned by one position."""
    from flowbelief.models.conditioners import RingEncoder

    torch.manual_seed(0)
    encoder = RingEncoder(features=40, ring=36, width=16)
    scan = torch.randn(5, 40)
    turned = torch.cat([scan[:, :36].roll(2, dims=-1), scan[:, 36:]], dim=-1)
    a = encoder.convolutions(scan[:, None, :36])
    b = encoder.convolutions(turned[:, None, :36])
    torch.testing.assert_close(b, a.roll(1, dims=-1))
    assert encoder(scan).shape == (5, 16)
    assert encoder(scan[None].expand(3, 5, 40)).shape == (3, 5, 16)


@pytest.mark.parametrize("encoder", ["mlp", "ring"])
def test_a_step_encoder_feeds_the_recurrent_net_on_every_path(encoder):
    """With a step encoder the forward pass (kernels or not), the prefix path and the
    streaming step agree."""
    config = ConditionerConfig(kind="gru", hidden=8, embedding=4, step_encoder=encoder,
                               step_width=12, ring_size=4 if encoder == "ring" else 0)
    net = build_conditioner(config, 7).eval()
    context, lengths = torch.randn(3, 6, 7), torch.tensor([6, 4, 1])
    with torch.no_grad():
        whole = net(context, lengths)
        state, stepped = None, []
        for k in range(6):
            out, state = net.step(context[:, k], state)
            stepped.append(out)
    stepped = torch.stack(stepped, 1)[torch.arange(3), lengths - 1]
    torch.testing.assert_close(stepped, whole, rtol=1e-5, atol=1e-6)
    with_grad = net(context.requires_grad_(), lengths)  # the nn.GRU path
    torch.testing.assert_close(with_grad.detach(), whole, rtol=1e-5, atol=1e-6)


def test_step_encoders_are_checked():
    with pytest.raises(ValueError, match="for the recurrent conditioners"):
        ConditionerConfig(kind="transformer", step_encoder="mlp")
    with pytest.raises(ValueError, match="needs ring_size > 0"):
        ConditionerConfig(kind="gru", step_encoder="ring")
    with pytest.raises(ValueError, match="step_encoder must be one of"):
        ConditionerConfig(kind="gru", step_encoder="cnn")
    assert "step_encoder" not in ConditionerConfig(kind="gru").to_dict()  # old configs
    again = ConditionerConfig.from_dict(ConditionerConfig(kind="gru", step_encoder="mlp").to_dict())
    assert again.step_encoder == "mlp"
