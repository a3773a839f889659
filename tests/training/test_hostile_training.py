"""Hostile inputs to `come-train`: `--ckpt_path last`/`best` without a run, a checkpoint on another cache, bad files.

kill -9 and `--ckpt_path last` across processes: tests/training/test_resume_bookkeeping.py.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import pytest
import torch

from come_distill.training.cli import come_train as train_with_args  # the function, not the entry point
from come_distill.training.cli import main as come_train

from synthetic_cache import make_cache

COMMON = ["--data.num_workers", "0", "--data.batch_size", "4", "--model.latent_dim", "16", "--model.num_pairs", "512",
          "--trainer.accelerator", "cpu", "--trainer.enable_progress_bar", "false",
          "--trainer.enable_model_summary", "false", "--trainer.check_val_every_n_epoch", "null"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("c") / "c", counts={"train": 24, "val": 6, "test": 6})


@pytest.fixture(scope="module")
def other_cache(tmp_path_factory):
    """A cache of another layer and image size (same feature dim): the issue's cross-evaluation."""
    return make_cache(tmp_path_factory.mktemp("o") / "o", counts={"train": 4, "val": 4, "test": 4}, layers=(6,),
                      seed=1)


def test_ckpt_path_best_or_last_without_a_run_is_a_message(cache, tmp_path, capsys):
    for which in ("best", "last"):
        assert come_train(["test", "--data.cache_dir", str(cache), *COMMON, "--trainer.logger", "false",
                           "--trainer.default_root_dir", str(tmp_path), "--ckpt_path", which]) == 2
        err = capsys.readouterr().err
        assert f"--ckpt_path {which}: no last.ckpt in {tmp_path}" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def trained(cache, tmp_path_factory):
    root = tmp_path_factory.mktemp("trained")
    assert come_train(["fit", "--data.cache_dir", str(cache), *COMMON, "--trainer.val_check_interval", "5",
                       "--trainer.max_steps", "5", "--trainer.default_root_dir", str(root)]) == 0
    return next(root.glob("lightning_logs/version_0/checkpoints/last.ckpt"))


@pytest.mark.parametrize("stage", ["test", "validate", "predict"])
def test_a_checkpoint_of_another_cache_is_refused_naming_each_difference(trained, other_cache, tmp_path, capsys,
                                                                         stage):
    args = [stage, "--data.cache_dir", str(other_cache), *COMMON, "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path), "--ckpt_path", str(trained),
            "--predict_writer.output", str(tmp_path / "p.h5")]
    assert come_train(args) == 2
    err = capsys.readouterr().err
    assert f"checkpoint {trained} was trained on another cache than {other_cache}" in err
    assert "layer: checkpoint 4, cache 6" in err and "--allow_cache_mismatch true" in err
    assert "Traceback" not in err
    assert come_train([*args, "--allow_cache_mismatch", "true"]) == 0  # deliberate cross-evaluation


def test_a_checkpoint_of_another_feature_dim_is_refused_even_with_the_override(trained, tmp_path, capsys):
    wide = make_cache(tmp_path / "wide", counts={"train": 2, "val": 2, "test": 2}, dim=24)
    assert come_train(["test", "--data.cache_dir", str(wide), *COMMON, "--trainer.logger", "false",
                       "--trainer.default_root_dir", str(tmp_path), "--ckpt_path", str(trained),
                       "--allow_cache_mismatch", "true"]) == 2
    err = capsys.readouterr().err
    assert "feature dim: checkpoint 16, cache 24" in err and "cannot read features of another dimension" in err


def test_a_truncated_or_text_checkpoint_is_a_message(trained, cache, tmp_path, capsys):
    broken = tmp_path / "last.ckpt"
    broken.write_bytes(trained.read_bytes()[: trained.stat().st_size // 2])
    text = tmp_path / "notes.ckpt"
    text.write_text("hello\n")
    for path in (broken, text):
        for stage in ("fit", "test"):
            assert come_train([stage, "--data.cache_dir", str(cache), *COMMON, "--trainer.logger", "false",
                               "--trainer.default_root_dir", str(tmp_path), "--ckpt_path", str(path)]) == 2
            err = capsys.readouterr().err
            assert f"checkpoint {path} cannot be read" in err and "truncated, damaged" in err
            last_two = err.strip().splitlines()[-2:]  # (under pytest LightningCLI warns about sys.argv first)
            assert "Traceback" not in err and last_two[0].startswith("come-train: error: checkpoint")
            assert last_two[1].startswith("(come-train: run with --debug")
    with pytest.raises(Exception, match="cannot be read"):
        come_train(["test", "--data.cache_dir", str(cache), *COMMON, "--ckpt_path", str(text), "--debug"])


@pytest.mark.parametrize("flags, expected", [
    (["--model.lr", "0"], "model.lr must be a positive number"),
    (["--model.min_lr", "1"], "0 <= model.min_lr <= model.lr"),
    (["--data.cache_dir", "/nonexistent/cache"], "cache directory /nonexistent/cache does not exist"),
    (["--model.loss", "bogus"], "unknown loss 'bogus'; registered losses"),
    (["--trainer.max_steps", "-1"], "the learning-rate schedule runs over trainer.max_steps: set it to >= 1 (got -1)"),
    (["--model.lr", "1e30", "--model.min_lr", "0"], "lower model.lr or check the cache"),
    (["--data.shuffle_buffer", "-5"], "data.shuffle_buffer must be at least 0 (0: no shuffling), got -5"),
    (["--model.num_pairs", "0"], "num_pairs (model.num_pairs) must be at least 1, got 0"),
    (["--model.group", "[0, 3]"], "a merge group is two sizes of at least 1 (e.g. 3x3), got [0, 3]"),
    (["--model.merge_ratios", "[]"], "merge ratios must be one or more numbers in [0, 1], got []"),
    (["--model.latent_dim", "0"], "in_dim, latent_dim and latent_dim * mlp_ratio must be at least 1"),
    (["--model.mlp_ratio", "0"], "in_dim, latent_dim and latent_dim * mlp_ratio must be at least 1"),
    (["--trainer.val_check_interval", "0"], "trainer.val_check_interval must be at least 1, got 0"),
    (["--trainer.accumulate_grad_batches", "0"], "trainer.accumulate_grad_batches must be at least 1, got 0"),
    (["--trainer.check_val_every_n_epoch", "0"], "trainer.check_val_every_n_epoch must be at least 1, got 0"),
    pytest.param(["--trainer.accelerator", "gpu"], "No supported gpu backend found",
                 marks=pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without a GPU")),
])
def test_bad_values_and_a_missing_cache_are_messages(cache, tmp_path, capsys, flags, expected):
    args = ["fit", "--data.cache_dir", str(cache), *COMMON, "--trainer.max_steps", "2", "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path), *flags]
    assert come_train(args) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err and "ZeroDivisionError" not in err


def test_the_runs_length_is_set_once_in_the_trainer(cache, tmp_path, capsys):
    with pytest.raises(SystemExit):
        come_train(["fit", "--data.cache_dir", str(cache), *COMMON, "--trainer.max_steps", "2", "--model.max_steps",
                    "5", "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path)])
    assert 'Linked "model.max_steps" must be given via "trainer.max_steps"' in capsys.readouterr().err


def test_fit_ckpt_path_last_in_a_new_run_trains_from_scratch_with_a_warning(cache, tmp_path):
    with pytest.warns(UserWarning, match="no last.ckpt in .* yet; training from scratch"):
        assert come_train(["fit", "--data.cache_dir", str(cache), *COMMON, "--trainer.max_steps", "2",
                           "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path),
                           "--ckpt_path", "last"]) == 0
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 2


def test_the_command_prints_two_lines_and_exit_2_and_the_traceback_on_request(cache, tmp_path, monkeypatch, capsys):
    argv = ["come-train", "fit", "--data.cache_dir", str(cache), "--model.lr", "0", "--trainer.logger", "false",
            "--trainer.default_root_dir", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", list(argv))  # as the console script runs it
    assert come_train() == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "LightningCLI's args parameter" not in err
    assert err.strip().splitlines()[-2:] == [  # after Lightning's "Seed set to 0"
        "come-train: error: model.lr must be a positive number, 0 <= model.min_lr <= model.lr and"
        " model.warmup_steps >= 0; got lr=0.0, min_lr=1e-06, warmup_steps=0",
        "(come-train: run with --debug or COME_DEBUG=1 to see the traceback)",
    ]
    monkeypatch.setattr(sys, "argv", list(argv))
    monkeypatch.setenv("COME_DEBUG", "1")
    with pytest.raises(ValueError, match="model.lr must be"):
        come_train()


def test_a_caller_with_its_own_argv_gets_no_lightning_noise(cache, tmp_path, monkeypatch):
    """come-quickstart and a sweep's worker call come-train's parser with their own sys.argv: neither LightningCLI's
    warning that both are given nor Lightning's own torch deprecation reaches their users."""
    monkeypatch.setattr(sys, "argv", ["come-quickstart", "--out", "qs", "--envs", "1"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train_with_args(["fit", "--data.cache_dir", str(cache), *COMMON, "--trainer.max_steps", "2",
                         "--trainer.logger", "false", "--trainer.default_root_dir", str(tmp_path)])
    said = [str(w.message) for w in caught]
    assert not [m for m in said if "LightningCLI's args parameter" in m or "LeafSpec" in m], said
