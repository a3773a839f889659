"""Loss space: the activated losses equal the reference Co-Me formulas on expp1(raw); raw is unchanged."""

import pickle

import pytest
import torch
import torch.nn.functional as F

from come_distill.common.seeding import batch_seed
from come_distill.training.losses import LOSSES, get_loss, sample_ordered_pairs
from come_distill.training.module import DistillModule


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw scores [2, 3, 4, 5] and integer-valued targets, so many target pairs tie."""
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(2, 3, 4, 5, generator=gen) * 2, torch.randint(0, 5, (2, 3, 4, 5), generator=gen).float()


def test_activated_ranking_is_the_reference_formula_on_the_same_pairs():
    raw, targets = _inputs()
    ranking = get_loss("ranking", space="activated", num_pairs=500)
    loss = ranking(raw, targets, generator=torch.Generator().manual_seed(3))

    s, t = raw.flatten(1), targets.flatten(1)
    hi, lo, valid = sample_ordered_pairs(t, 500, torch.Generator().manual_seed(3))
    assert valid.all()
    # The reference's pair (a, b) has either orientation; flip half of them to show it does not matter.
    flip = torch.rand(hi.shape, generator=torch.Generator().manual_seed(4)) < 0.5
    a, b = torch.where(flip, lo, hi), torch.where(flip, hi, lo)
    expp1 = s.exp() + 1
    diff = expp1.gather(1, a) - expp1.gather(1, b)
    sign = (t.gather(1, a) - t.gather(1, b)).sign()
    reference = F.softplus(-diff * sign).mean()
    torch.testing.assert_close(loss, reference)


def test_activated_mse_is_the_z_normalised_mse_on_expp1():
    raw, targets = _inputs(1)
    loss = get_loss("mse", space="activated")(raw, targets)

    def z(x: torch.Tensor) -> torch.Tensor:  # the project's population std, eps 1e-3 as the reference
        return (x - x.mean(1, keepdim=True)) / (x.std(1, correction=0, keepdim=True) + 1e-3)

    expected = ((z(raw.flatten(1).exp() + 1) - z(targets.flatten(1))) ** 2).mean()
    torch.testing.assert_close(loss, expected)


def _draws(name: str) -> dict[str, torch.Generator]:
    """A fresh, equally seeded generator for a sampling loss, so two calls draw the same pairs."""
    return {"generator": torch.Generator().manual_seed(0)} if name == "ranking" else {}


@pytest.mark.parametrize("name", ["ranking", "mse"])
def test_raw_space_is_the_loss_itself_and_activated_differs(name):
    raw, targets = _inputs(2)
    raw.requires_grad_(True)
    direct = LOSSES[name].fn(raw, targets, **_draws(name))
    torch.testing.assert_close(get_loss(name)(raw, targets, **_draws(name)), direct)
    torch.testing.assert_close(get_loss(name, space="raw")(raw, targets, **_draws(name)), direct)
    activated = get_loss(name, space="activated")(raw, targets, **_draws(name))
    (g_raw,) = torch.autograd.grad(direct, raw)
    (g_act,) = torch.autograd.grad(activated, raw)
    assert not torch.allclose(g_raw, g_act)


def test_unknown_space_names_the_choices():
    with pytest.raises(KeyError, match="unknown loss space 'expp1'.*activated.*raw"):
        get_loss("mse", space="expp1")


def test_module_trains_on_the_chosen_space():
    gen = torch.Generator().manual_seed(0)
    batch = {
        "features": torch.randn(2, 2, 3, 3, 8, generator=gen),
        "target": torch.rand(2, 2, 3, 3, generator=gen),
        "key": ["a/0", "b/0"],
    }
    for name in ("ranking", "mse"):
        module = DistillModule(in_dim=8, latent_dim=8, loss=name, loss_space="activated", num_pairs=16)
        scores, loss = module._scores_and_loss(batch)
        draws = {"generator": torch.Generator().manual_seed(batch_seed(batch["key"], 0))} if name == "ranking" else {}
        options = {"num_pairs": 16} if name == "ranking" else {}
        expected = LOSSES[name].fn(scores.exp() + 1, batch["target"], **options, **draws)
        torch.testing.assert_close(loss, expected)
    with pytest.raises(KeyError, match="unknown loss space"):
        DistillModule(in_dim=8, latent_dim=8, loss_space="log")


@pytest.mark.parametrize("space", ["raw", "activated"])
def test_bound_loss_pickles(space):
    """A module's loss must survive pickling (spawned DDP workers receive the module pickled)."""
    raw, targets = _inputs(3)
    loss = get_loss("mse", space=space)
    torch.testing.assert_close(pickle.loads(pickle.dumps(loss))(raw, targets), loss(raw, targets))
