"""Losses: registry, uniform ordered-pair sampling, ranking and z-normalised MSE behaviour."""

import itertools
import math
import time

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chisquare, spearmanr

from come_distill.common.seeding import batch_seed
from come_distill.training import losses
from come_distill.training.losses import LOSSES, get_loss, mse_loss, ranking_loss, register_loss, sample_ordered_pairs
from come_distill.training.module import DistillModule

small_targets = st.lists(st.integers(0, 4), min_size=1, max_size=30).map(lambda v: torch.tensor([v], dtype=torch.float))


def test_registry():
    assert {"ranking", "mse"} <= set(LOSSES)
    with pytest.raises(KeyError, match="registered losses: .*mse.*ranking"):
        get_loss("nope")
    with pytest.raises(TypeError):
        get_loss("mse", num_pairs=3)
    with pytest.raises(ValueError, match="already registered"):
        register_loss("mse")(mse_loss)
    loss = get_loss("ranking", num_pairs=64, generator=torch.Generator().manual_seed(0))
    assert loss(torch.randn(2, 10), torch.randn(2, 10)).shape == ()


def test_registry_entries_say_what_each_loss_takes():
    assert (LOSSES["ranking"].fn, LOSSES["ranking"].options, LOSSES["ranking"].draws) == (
        ranking_loss, ("num_pairs",), True)
    assert (LOSSES["mse"].fn, LOSSES["mse"].options, LOSSES["mse"].draws) == (mse_loss, (), False)


def test_a_declared_option_or_draw_the_loss_does_not_take_fails_at_registration(monkeypatch):
    monkeypatch.setattr(losses, "LOSSES", dict(LOSSES))
    with pytest.raises(TypeError):
        register_loss("mse_pairs", options=("num_pairs",))(mse_loss)
    with pytest.raises(TypeError):
        register_loss("mse_drawn", draws=True)(mse_loss)
    assert "mse_pairs" not in losses.LOSSES and "mse_drawn" not in losses.LOSSES


def test_the_module_passes_a_new_loss_what_its_entry_names(monkeypatch):
    """No change to the module for a new loss: its options come from the hyper-parameters, a draw is seeded per batch."""
    monkeypatch.setattr(losses, "LOSSES", dict(LOSSES))
    seen = {}

    @register_loss("probe", options=("num_pairs", "weight_decay"), draws=True)
    def probe(scores, targets, num_pairs, weight_decay, generator):
        seen.update(num_pairs=num_pairs, weight_decay=weight_decay, seed=generator.initial_seed())
        return scores.mean()

    module = DistillModule(in_dim=8, latent_dim=8, loss="probe", num_pairs=7, weight_decay=0.5)
    batch = {"features": torch.randn(2, 1, 3, 3, 8), "target": torch.rand(2, 1, 3, 3), "key": ["a/0", "b/0"]}
    module._scores_and_loss(batch)
    assert seen == {"num_pairs": 7, "weight_decay": 0.5, "seed": batch_seed(batch["key"], 0)}


@settings(max_examples=50, deadline=None)
@given(small_targets, st.integers(0, 2**31))
def test_sampled_pairs_are_strictly_ordered(targets, seed):
    hi, lo, valid = sample_ordered_pairs(targets, 256, torch.Generator().manual_seed(seed))
    has_pair = bool(targets.max() > targets.min())
    assert valid.tolist() == [has_pair]
    if has_pair:
        assert (targets[0, hi[0]] > targets[0, lo[0]]).all()


def test_pairs_are_uniform_over_ordered_pairs():
    targets = torch.tensor([[2.0, 0.0, 1.0, 1.0, 3.0, 0.0, 1.0, 3.0]])
    pairs = [(i, j) for i, j in itertools.permutations(range(8), 2) if targets[0, i] > targets[0, j]]
    hi, lo, _ = sample_ordered_pairs(targets, 300_000, torch.Generator().manual_seed(0))
    counts = torch.zeros(8, 8, dtype=torch.long).index_put_((hi[0], lo[0]), torch.tensor(1), accumulate=True)
    observed = [counts[i, j].item() for i, j in pairs]
    assert sum(observed) == 300_000  # no mass on tied or reversed pairs
    assert chisquare(observed).pvalue > 1e-3


def test_batched_rows_are_independent():
    targets = torch.stack([torch.arange(6.0), torch.zeros(6), torch.arange(6.0).flip(0)])
    hi, lo, valid = sample_ordered_pairs(targets, 1000, torch.Generator().manual_seed(1))
    assert valid.tolist() == [True, False, True]
    for row in (0, 2):
        assert (targets[row, hi[row]] > targets[row, lo[row]]).all()


def test_ranking_loss_prefers_agreeing_scores():
    gen = torch.Generator().manual_seed(0)
    targets = torch.rand(2, 3, 6, 7, generator=gen)
    agree = ranking_loss(4 * targets, targets, generator=torch.Generator().manual_seed(1))
    random = ranking_loss(torch.rand(targets.shape, generator=gen), targets, generator=torch.Generator().manual_seed(1))
    disagree = ranking_loss(-4 * targets, targets, generator=torch.Generator().manual_seed(1))
    assert agree < random < disagree


def test_ranking_loss_is_the_mean_softplus_over_ordered_pairs():
    scores, targets = torch.tensor([[0.5, -1.0, 2.0]]), torch.tensor([[1.0, 0.0, 0.0]])
    # Ordered pairs (hi, lo): (0, 1) and (0, 2), 0 with the higher target; loss = softplus(score_lo - score_hi).
    expected = (torch.nn.functional.softplus(torch.tensor(-1.5)) + torch.nn.functional.softplus(torch.tensor(1.5))) / 2
    got = ranking_loss(scores, targets, num_pairs=200_000, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(got, expected, rtol=1e-2, atol=0)  # 200k uniform draws of the two pairs
    assert ranking_loss(torch.zeros(1, 5), torch.arange(5.0)[None]).item() == pytest.approx(math.log(2))


def test_gradient_descent_on_the_ranking_loss_learns_the_targets_order():
    targets = torch.rand(1, 50, generator=torch.Generator().manual_seed(0))
    scores = torch.zeros(1, 50, requires_grad=True)
    losses = []
    for step in range(20):
        loss = ranking_loss(scores, targets, num_pairs=1024, generator=torch.Generator().manual_seed(step))
        (grad,) = torch.autograd.grad(loss, scores)
        with torch.no_grad():
            scores -= 10.0 * grad
        losses.append(loss.item())
    assert losses[0] == pytest.approx(math.log(2)) and losses[-1] < 0.6 * losses[0]
    assert spearmanr(scores.detach()[0], targets[0]).statistic > 0.9  # higher score = higher target, not reversed


def test_all_ties_give_zero_loss_and_zero_gradient():
    scores = torch.randn(2, 4, 4, requires_grad=True)
    loss = ranking_loss(scores, torch.ones(2, 4, 4))
    loss.backward()
    assert loss.item() == 0.0
    assert torch.equal(scores.grad, torch.zeros_like(scores))


def test_tied_segment_does_not_dilute_the_others():
    scores, targets = torch.randn(1, 30), torch.rand(1, 30)
    alone = ranking_loss(scores, targets, generator=torch.Generator().manual_seed(0))
    scores2, targets2 = torch.cat([scores, torch.randn(1, 30)]), torch.cat([targets, torch.ones(1, 30)])
    padded = ranking_loss(scores2, targets2, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(alone, padded)


def test_ranking_is_deterministic_with_a_generator():
    scores, targets = torch.randn(2, 100), torch.randn(2, 100)
    a = ranking_loss(scores, targets, generator=torch.Generator().manual_seed(3))
    b = ranking_loss(scores, targets, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_ranking_is_vectorised():
    scores = torch.randn(4, 8, 37, 37, requires_grad=True)
    targets = torch.rand(4, 8, 37, 37)
    start = time.perf_counter()
    ranking_loss(scores, targets, num_pairs=2**16).backward()
    assert time.perf_counter() - start < 2.0
    assert scores.grad.isfinite().all()


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31), st.floats(0.5, 20.0), st.floats(-100.0, 100.0))
def test_mse_is_invariant_to_positive_affine_scores(seed, scale, shift):
    gen = torch.Generator().manual_seed(seed)
    scores, targets = torch.randn(3, 64, generator=gen), torch.randn(3, 64, generator=gen)
    base = mse_loss(scores, targets)
    torch.testing.assert_close(mse_loss(scale * scores + shift, targets), base, rtol=5e-3, atol=1e-4)


def test_mse_is_zero_for_matching_ranks_and_four_for_reversed():
    targets = torch.randn(2, 3, 5, 5)
    assert mse_loss(2 * targets + 1, targets).item() < 1e-5
    torch.testing.assert_close(mse_loss(-targets, targets), torch.tensor(4.0), rtol=5e-3, atol=0)  # eps 1e-3 in the std


@pytest.mark.parametrize("name", ["ranking", "mse"])
def test_gradients_are_finite_for_degenerate_segments(name):
    scores = torch.randn(3, 2, 3, 3, requires_grad=True)
    targets = torch.stack([torch.ones(2, 3, 3), torch.rand(2, 3, 3), torch.zeros(2, 3, 3)])
    loss = get_loss(name)(scores, targets)
    loss.backward()
    assert loss.isfinite() and scores.grad.isfinite().all()
    one_patch = torch.randn(2, 1, requires_grad=True)
    get_loss(name)(one_patch, torch.rand(2, 1)).backward()
    assert one_patch.grad.isfinite().all()
