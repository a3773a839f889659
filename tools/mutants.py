#!/usr/bin/env python3
"""Mutation check: plant one small, plausible bug at a time in a scratch copy of the tree and run the tests that
should catch it. Every mutant must be caught; a survivor means a test does not guard what it claims to.

Not part of CI (README, "Developing"). The real checkout is only read: each mutant gets its own copy of the
tracked and untracked-but-not-ignored files, imported through PYTHONPATH. Exit status 0 when every mutant was
caught; 1 when one survived, its snippet is gone (the code moved: update the table) or its tests errored or
timed out; 2 when the unmutated tree fails the selected tests (the baseline), so no result would mean anything.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    """A bug: in `file`, the one occurrence of `original` becomes `replacement`; `tests` (pytest args) must fail."""

    name: str
    file: str
    original: str
    replacement: str
    tests: tuple[str, ...]
    bug: str


FULL_DISK = ("tests/cache/test_cache_io.py::"
             "test_a_full_disk_at_any_write_step_is_a_cache_write_error_and_loses_nothing_finished")
INT8_TRAVEL = ("tests/training/test_datamodule_batches.py::"
               "test_int8_features_travel_as_stored_and_are_dequantized_after_the_transfer")
MASK_IMAGE = "tests/training/test_training.py::test_mask_image_rows_show_the_frames_the_teachers_mask_and_the_predictors"
LOGGED_IMAGE = (
    "tests/training/test_training.py::test_tensorboard_mask_image_is_the_first_validation_segment_under_the_final_predictor"
)
DENSE_EQUAL = "tests/merging/test_merging.py::test_bias_makes_merged_attention_equal_dense_attention_for_group_constant_tokens"

MUTANTS = (
    # ---- cache: pooling, write errors, resume, int8, checksums, sharding ---------------------------------
    Mutant("pool-max", "come_distill/backbones/teacher.py",
           "F.avg_pool2d(confidence.reshape(b * s, 1, h, w).float(), patch_size)",
           "F.max_pool2d(confidence.reshape(b * s, 1, h, w).float(), patch_size)",
           ("tests/cache/test_cache_builder.py::test_pooling_is_the_mean_of_each_patch_as_in_the_vggt_golden",),
           "per-patch confidence max-pooled instead of averaged"),
    Mutant("write-error-raw-at-close", "come_distill/cache/writer.py",
           "            os.replace(shard.path, final)\n        except OSError as err:\n"
           "            self._fail(split, shard, err)",
           "            os.replace(shard.path, final)\n        except OSError:\n            raise",
           (FULL_DISK,),
           "an OSError at shard close, fsync or rename escapes raw (no CacheWriteError), the half shard left"),
    Mutant("write-error-raw-at-add", "come_distill/cache/writer.py",
           "            shard.add(key, fields)\n        except OSError as err:\n"
           "            self._fail(split, shard, err)",
           "            shard.add(key, fields)\n        except OSError:\n            raise",
           (FULL_DISK,),
           "an OSError while adding a sample escapes raw, the open shard never dropped"),
    Mutant("write-error-raw-at-manifest", "come_distill/cache/writer.py",
           "except OSError as err:  # the manifest on disk still lists the shards before this one",
           "except KeyError as err:  # the manifest on disk still lists the shards before this one",
           (FULL_DISK,),
           "an OSError while publishing a finished shard's manifest escapes raw, the shard half listed"),
    Mutant("resume-forgets-first-shard", "come_distill/cache/manifest.py",
           'for shard in split["shards"]:\n                    keys.update(shard["keys"])',
           'for shard in split["shards"][1:]:\n                    keys.update(shard["keys"])',
           ("tests/cache/test_cache_builder.py::test_interrupted_build_resumes_to_exactly_the_same_samples",
            "tests/cache/test_kill_resume.py"),
           "a resumed build does not know the first shard's segments and writes them a second time"),
    Mutant("rank-partition", "come_distill/cache/builder.py",
           "if i % cfg.world_size == cfg.rank]",
           "if i % cfg.world_size == 0]",
           ("tests/cache/test_cache_builder.py::test_ranks_write_disjoint_shards_listed_in_one_manifest",),
           "every rank of a distributed build caches rank 0's segments"),
    Mutant("half-a-distributed-cache-complete", "come_distill/cache/manifest.py",
           'merged["complete"] = all(p.get("complete") for p in parts) and len(parts) == parts[0].get("world_size", 0)',
           'merged["complete"] = all(p.get("complete") for p in parts)',
           ("tests/cache/test_cache_builder.py::test_ranks_write_disjoint_shards_listed_in_one_manifest",),
           "a distributed cache reads complete once any one rank has finished"),
    Mutant("int8-floor", "come_distill/cache/schema.py",
           "np.clip(np.rint(scaled, out=scaled), -127, 127, out=scaled)",
           "np.clip(np.floor(scaled, out=scaled), -127, 127, out=scaled)",
           ("tests/cache/test_cache_io.py::test_int8_features_round_trip_within_half_a_step",),
           "int8 quantisation truncates instead of rounding"),
    Mutant("int8-scale", "come_distill/cache/schema.py",
           "scale = (absmax / 127).astype(np.float16)",
           "scale = (absmax / 128).astype(np.float16)",
           ("tests/cache/test_cache_io.py::test_int8_features_round_trip_within_half_a_step",),
           "int8 scale off by one step: the largest values clip"),
    Mutant("dequantize-drops-scale", "come_distill/cache/stream.py",
           'batch["features"] = batch["features"].to(torch.float16).mul_(scale)',
           'batch["features"] = batch["features"].to(torch.float16)',
           (INT8_TRAVEL,),
           "int8 features become float16 without their scale"),
    Mutant("checksum-ignored", "come_distill/cache/reader.py",
           "if digest != shard.sha256:",
           "if digest != shard.sha256 and size != shard.bytes:",
           ("tests/cache/test_cache_io.py::test_corrupt_shard_is_an_error_naming_the_file_or_skipped",),
           "a shard of the right size but other bytes passes verification"),
    Mutant("sharding-overlap", "come_distill/cache/stream.py",
           "shards = shards[consumer::consumers]",
           "shards = shards[consumer:]",
           ("tests/cache/test_cache_io.py::test_consumers_read_disjoint_parts_that_cover_the_split",),
           "DataLoader workers / ranks read overlapping shards"),
    Mutant("shuffle-drops-its-tail", "come_distill/cache/stream.py",
           "    rng.shuffle(buffer)\n    yield from buffer\n",
           "    rng.shuffle(buffer)\n",
           ("tests/cache/test_cache_io.py::test_consumers_read_disjoint_parts_that_cover_the_split",),
           "the shuffle buffer's last samples are never yielded"),
    Mutant("resume-skips-batches-not-samples", "come_distill/cache/stream.py",
           "return len(range(worker, self.skip_batches, workers)) * self.batch_size",
           "return len(range(worker, self.skip_batches, workers))",
           ("tests/training/test_determinism.py::test_resumed_fit_ends_with_the_same_weights",),
           "a resumed fit fast-forwards by batches counted as samples, so it sees other data"),
    # ---- data: splits, segments, augmentation, images, teacher layers and targets ------------------------
    Mutant("split-leak", "come_distill/sources/datasets.py",
           "result[split] = sorted(order[start : start + count], key=lambda t: t.key)",
           "result[split] = sorted(order[max(0, start - 1) : start + count], key=lambda t: t.key)",
           ("tests/sources/test_sources.py::test_split_by_trajectory_is_disjoint_deterministic_and_order_free",),
           "a trajectory leaks from one split into the next"),
    Mutant("segments-overlap", "come_distill/sources/datasets.py",
           "stride = length * frame_step if stride is None else stride",
           "stride = length if stride is None else stride",
           ("tests/sources/test_sources.py::test_segments_frame_step_and_stride",),
           "with a frame step, default segments overlap"),
    Mutant("augment-never-full-length", "come_distill/training/augment.py",
           "window = int(torch.randint(self.min_frames, length + 1, (), generator=gen))",
           "window = int(torch.randint(self.min_frames, length, (), generator=gen))",
           ("tests/training/test_datamodule_batches.py::test_draws_depend_on_the_keys_and_seed_only",),
           "the crop window never keeps the whole segment"),
    Mutant("augment-one-order-for-all", "come_distill/training/augment.py",
           "return start + torch.argsort(torch.rand(len(keys), length, generator=gen), dim=1)",
           "return start + torch.argsort(torch.rand(1, length, generator=gen), dim=1).expand(len(keys), -1)",
           ("tests/training/test_datamodule_batches.py::test_draws_depend_on_the_keys_and_seed_only",),
           "every segment of a batch gets the same frame order"),
    Mutant("batch-seed-ignores-salt", "come_distill/common/seeding.py",
           'return zlib.crc32("\\n".join(keys).encode(), salt & 0xFFFFFFFF)',
           'return zlib.crc32("\\n".join(keys).encode())',
           ("tests/training/test_datamodule_batches.py::test_draws_depend_on_the_keys_and_seed_only",),
           "augmentation and pair draws ignore the seed"),
    Mutant("validation-on-the-test-split", "come_distill/training/datamodule.py",
           'return self._loader("val", train=False)',
           'return self._loader("test", train=False)',
           ("tests/training/test_training.py::test_each_validation_measures_only_its_own_pass",),
           "validation (and checkpoint selection) reads the test split"),
    Mutant("crop-not-centred", "come_distill/sources/images.py",
           "top, left = (rh - height) // 2, (rw - width) // 2",
           "top, left = 0, (rw - width) // 2",
           ("tests/sources/test_images.py::test_cover_resize_and_centre_crop_geometry",),
           "the cover crop of a portrait frame keeps its top instead of its centre"),
    Mutant("layer-off-by-one", "come_distill/backbones/dinov2.py",
           "            x = block(x)\n            if number in wanted:\n"
           "                intermediates[number] = x[:, self.num_prefix_tokens :]",
           "            if number in wanted:\n                intermediates[number] = x[:, self.num_prefix_tokens :]\n"
           "            x = block(x)",
           ("tests/backbones/test_backbones_teacher.py::test_generic_adapter_matches_native",),
           "--layer L returns block L-1's output (the input of block L)"),
    Mutant("min-target-is-max", "come_distill/backbones/teacher.py",
           'torch.minimum(confidence["depth"], confidence["point"])',
           'torch.maximum(confidence["depth"], confidence["point"])',
           ("tests/backbones/test_backbones_teacher.py",),
           "the `min` target takes the per-pixel maximum"),
    # ---- training: losses, schedule, init, pictures ------------------------------------------------------
    Mutant("ranking-sign", "come_distill/training/losses.py",
           "F.softplus(scores.gather(1, lo) - scores.gather(1, hi))",
           "F.softplus(scores.gather(1, hi) - scores.gather(1, lo))",
           ("tests/training/test_losses.py::test_gradient_descent_on_the_ranking_loss_learns_the_targets_order",),
           "the ranking loss rewards the reversed order"),
    Mutant("ranking-ties-are-pairs", "come_distill/training/losses.py",
           'below = torch.searchsorted(ranked, ranked, side="left")',
           'below = torch.searchsorted(ranked, ranked, side="right")',
           ("tests/training/test_losses.py::test_pairs_are_uniform_over_ordered_pairs",),
           "tied (and identical) patches are sampled as ranking pairs"),
    Mutant("mse-not-standardised", "come_distill/training/losses.py",
           "return (x - x.mean(dim=1, keepdim=True)) / (x.std(dim=1, correction=0, keepdim=True) + eps)",
           "return x - x.mean(dim=1, keepdim=True)",
           ("tests/training/test_losses.py::test_mse_is_invariant_to_positive_affine_scores",),
           "the mse loss centres but does not scale"),
    Mutant("lr-linear", "come_distill/training/module.py",
           "0.5 * (1.0 + math.cos(math.pi * progress))",
           "(1.0 - progress)",
           ("tests/training/test_training.py::test_learning_rate_warms_up_linearly_then_follows_cosine_annealing",),
           "the learning rate decays linearly, not by the cosine"),
    Mutant("lr-warmup-starts-at-zero", "come_distill/training/module.py",
           "return (step + 1) / warmup",
           "return step / warmup",
           ("tests/training/test_training.py::test_learning_rate_warms_up_linearly_then_follows_cosine_annealing",),
           "warm-up starts at lr 0 (the first step does nothing)"),
    Mutant("no-weight-decay", "come_distill/training/module.py",
           "lr=hp.lr, weight_decay=hp.weight_decay)",
           "lr=hp.lr, weight_decay=0.0)",
           ("tests/training/test_training.py::test_learning_rate_warms_up_linearly_then_follows_cosine_annealing",),
           "model.weight_decay is ignored"),
    Mutant("init-from-ignored", "come_distill/training/module.py",
           "self.predictor.load_state_dict(theirs)",
           "self.predictor.load_state_dict(own)",
           ("tests/training/test_training.py::test_starts_from_the_reference_come_predictor",),
           "model.init_from checks the checkpoint but never loads it"),
    Mutant("metric-never-reset", "come_distill/training/module.py",
           "        metrics.reset()\n",
           "",
           ("tests/training/test_training.py::test_each_validation_measures_only_its_own_pass",),
           "validation metrics accumulate over every validation of the run"),
    Mutant("mask-image-module-row", "come_distill/training/module.py",
           'grid_batch["thumb"], grid_batch["target"], grid_batch["scores"], p=p',
           'grid_batch["thumb"], grid_batch["target"], grid_batch["target"], p=p',
           (LOGGED_IMAGE,),
           "the logged image shows the teacher's mask in the predictor's row"),
    Mutant("mask-image-rows", "come_distill/evaluation/pictures.py",
           "for x in (target, scores.detach())",
           "for x in (target, target)",
           (MASK_IMAGE,),
           "the picture draws the teacher's mask in the predictor's row"),
    # ---- sweep and export --------------------------------------------------------------------------------
    Mutant("iou-figure-reversed", "come_distill/sweep/plots.py",
           "points = [cells[k] for k in keys]",
           "points = [cells[k] for k in keys][::-1]",
           ("tests/sweep/test_sweep.py::test_figures_decode_and_hold_what_was_swept",),
           "the IoU-vs-p figure draws a variant's values in reverse"),
    Mutant("best-variant-is-worst", "come_distill/sweep/aggregate.py",
           "return max(means, key=means.get) if means else None",
           "return min(means, key=means.get) if means else None",
           ("tests/sweep/test_sweep.py::test_summary_has_variants_baselines_and_the_best_marked",),
           "summary.md stars the variant with the lowest mean IoU"),
    Mutant("other-group-reuses-own-test", "come_distill/sweep/scoring.py",
           'if list(group) == own["group"] and set(ratios) <= set(own["merge_ratios"]):',
           'if set(ratios) <= set(own["merge_ratios"]):',
           ("tests/sweep/test_sweep.py::test_checkpoint_evaluation_reproduces_the_runs_own_test",),
           "results at another group size are the run's own 3x3 test copied"),
    Mutant("export-inject-index", "come_distill/predictor/model.py",
           '"inject_block_idx": None if layer is None else layer - 1,',
           '"inject_block_idx": layer,',
           ("tests/export/test_export.py",),
           "the Co-Me config attaches the predictor one block late"),
    Mutant("export-float16", "come_distill/predictor/model.py",
           'v.detach().to("cpu", torch.bfloat16).contiguous()',
           'v.detach().to("cpu", torch.float16).contiguous()',
           ("tests/export/test_export.py",),
           "the Co-Me checkpoint is written in float16, not the runtime's bfloat16"),
    Mutant("record-ignores-weights", "come_distill/predictor/record.py",
           'TEACHER_FIELDS = ("teacher", "teacher_config", "teacher_sha256")',
           'TEACHER_FIELDS = ("teacher", "teacher_config")',
           ("tests/accelerate/test_hostile_provenance.py::test_a_predictor_of_other_weights_is_refused_in_two_lines",),
           "a predictor meets a teacher of other weights and nobody compares the weights"),
    Mutant("sweep-keeps-runs-of-a-rebuilt-cache", "come_distill/sweep/runner.py",
           "elif trained != caches[cache_dir]:",
           "elif False:",
           ("tests/sweep/test_hostile_sweep_provenance.py",),
           "a cache rebuilt at the same path leaves the sweep's old runs finished"),
    Mutant("hub-loads-non-strictly", "come_distill/predictor/model.py",
           'return super()._from_pretrained(**{**kwargs, "strict": True})',
           "return super()._from_pretrained(**kwargs)",
           ("tests/predictor/test_record.py::test_a_hub_folder_whose_weights_lost_or_gained_a_tensor_is_refused",),
           "from_pretrained leaves a layer whose tensor is missing random"),
    Mutant("children-outlive-the-command", "come_distill/common/processes.py",
           "                self.stop(running)\n",
           "",
           ("tests/sweep/test_hostile_sweep_signals.py::test_children_end_with_the_command_that_started_them",),
           "a command ended by SIGTERM leaves its child processes running"),
    # ---- masks, IoU and metrics (the one rule of DESIGN.md) ---------------------------------------------
    Mutant("mask-threshold-inclusive", "come_distill/merge/rule.py",
           "return (flat < threshold).reshape(grouped.shape)",
           "return (flat <= threshold).reshape(grouped.shape)",
           ("tests/merge/test_rule.py::test_linear_quantile_at_interpolation_boundaries",),
           "a group exactly at the quantile is merged (the rule says strictly below)"),
    Mutant("mask-quantile-nearest", "come_distill/merge/rule.py",
           'interpolation="linear")',
           'interpolation="nearest")',
           ("tests/merge/test_rule.py::test_linear_quantile_at_interpolation_boundaries",),
           "the quantile is not linearly interpolated"),
    Mutant("group-score-max", "come_distill/merge/rule.py",
           "return blocks.mean(dim=(3, 5))",
           "return blocks.amax(dim=(3, 5))",
           ("tests/merge/test_rule.py::test_group_scores_mean_and_remainder",),
           "a group scores its best patch, not the mean of its patches"),
    Mutant("iou-empty-is-zero", "come_distill/merge/rule.py",
           "torch.where(union > 0, inter / union.clamp_min(1), 1.0)",
           "torch.where(union > 0, inter / union.clamp_min(1), 0.0)",
           ("tests/merge/test_rule.py::test_iou_values",),
           "two empty masks count as disagreeing"),
    Mutant("metric-raw-scores", "come_distill/training/module.py",
           "activated = activate(scores.detach())",
           "activated = scores.detach()",
           ("tests/evaluation/test_metrics.py::test_module_validation_activates_once_for_the_metric_and_the_picture",),
           "validation ranks raw scores, not the activated ones the runtime ranks"),
    Mutant("iou-ci-over-n", "come_distill/evaluation/statistics.py",
           "return t_975(n - 1) * std / math.sqrt(n)",
           "return t_975(n - 1) * std / n",
           ("tests/evaluation/test_metrics.py::test_mean_and_ci_on_a_hand_example",),
           "the 95% interval divides by n instead of sqrt(n)"),
    # ---- come-accelerate ---------------------------------------------------------------------------------
    Mutant("depth-scale-on-all-pixels", "come_distill/accelerate/depth.py",
           'scale = reference[named["unmerged"]].mean() / pred[named["unmerged"]].mean().clamp(min=1e-6)',
           'scale = reference[named["all"]].mean() / pred[named["all"]].mean().clamp(min=1e-6)',
           ("tests/accelerate/test_accelerate_metrics.py::test_depth_errors_by_hand",),
           "the depth scale is aligned on merged pixels too (the reference aligns on unmerged ones)"),
    Mutant("depth-delta-one-sided", "come_distill/accelerate/depth.py",
           "ratio = torch.maximum(p / r, r / p)",
           "ratio = p / r",
           ("tests/accelerate/test_accelerate_metrics.py::test_depth_errors_by_hand",),
           "delta < 1.25 counts every too-small depth as right"),
    # ---- merging runtime ---------------------------------------------------------------------------------
    Mutant("merge-takes-first-member", "come_distill/merge/packing.py",
           "reduced = members.mean(dim=1)",
           "reduced = members[:, 0]",
           ("tests/merging/test_merging.py::test_split_restores_kept_tokens_and_replicates_means",),
           "a merged group becomes its first token, not the mean of its tokens"),
    Mutant("pick-takes-corner", "come_distill/merge/packing.py",
           "reduced = flat[self.groups[:, (gh // 2) * gw + gw // 2]]",
           "reduced = flat[self.groups[:, 0]]",
           ("tests/merging/test_merging.py::test_pick_keeps_the_centre_token_and_drop_keeps_the_fill",),
           "pick mode keeps a group's corner token, not its centre"),
    Mutant("merged-weight-off-by-one", "come_distill/merge/packing.py",
           "weights[group_positions] = float(size)",
           "weights[group_positions] = float(size - 1)",
           (DENSE_EQUAL,),
           "a merged token's attention bias is log(G - 1), not log(G)"),
    Mutant("padding-keys-visible", "come_distill/merging/segments.py",
           'keys = torch.full((count * self.longest,), float("-inf"), device=index.device)',
           "keys = torch.zeros((count * self.longest,), device=index.device)",
           ("tests/merging/test_merging.py::test_the_attention_backends_agree",),
           "the padded backend attends to the padding keys of shorter segments"),
    Mutant("global-attention-per-frame", "come_distill/merging/segments.py",
           "Segments(layout.sequence_offsets(merged.frames), layout.weights, layout.unit_weights)",
           "Segments(layout.offsets, layout.weights, layout.unit_weights)",
           (DENSE_EQUAL,),
           "global attention over merged tokens stays inside each frame"),
    Mutant("positions-float-mean", "come_distill/merge/packing.py",
           'return layout.pack(positions.long() if rule == "floor" else positions.float())',
           "return layout.pack(positions.float())",
           ("tests/merging/test_reference_vggt.py::test_the_merged_vggt_equals_the_reference_runtime",),
           "a merged token's RoPE position is the float mean, not the reference's rounded-down one"),
    Mutant("direct-mlp-unmerged", "come_distill/merging/blocks.py",
           "return repack.split(block.mlp(repack.merge(normed)))",
           "return block.mlp(normed)",
           ("tests/merging/test_merging_direct.py::"
            "test_direct_vggt_equals_the_dense_model_on_group_means_of_every_sublayer_input",),
           "the direct variant runs its MLPs on the dense stream, not on the merged tokens"),
    # ---- issue 28, clusters 4-6: intervals at several ratios, resume paths of the newer sources, outputs read --
    Mutant("ci-std-over-all-ratios", "come_distill/evaluation/statistics.py",
           "half_width(values.std(dim=0), n)",
           "half_width(values.std(), n)",
           ("tests/evaluation/test_intervals_many_ratios.py",),
           "the interval's standard deviation is taken over every ratio at once, not per ratio"),
    Mutant("sweep-figure-bars-of-the-first-seed", "come_distill/sweep/plots.py",
           "cells, over = aggregate([e.metrics for e in es], ratios)",
           "cells, over = aggregate([es[0].metrics], ratios)",
           ("tests/sweep/test_sweep_intervals.py::test_figure_bars_are_each_ratios_interval_over_its_seeds",),
           "iou_vs_p's error bars are the first seed's, not the interval over the variant's seeds"),
    Mutant("sweep-one-seed-shows-one-ratios-interval", "come_distill/sweep/aggregate.py",
           'metrics[0].get(f"{name}_ci_low"), metrics[0].get(f"{name}_ci_high")',
           'metrics[0].get(f"iou@{ratios[0]:g}_ci_low"), metrics[0].get(f"iou@{ratios[0]:g}_ci_high")',
           ("tests/sweep/test_sweep_intervals.py::test_summary_cells_are_each_metrics_interval_over_its_seeds",),
           "a one-seed variant shows the first ratio's interval over segments in every column"),
    Mutant("sweep-summary-interval-ends-swapped", "come_distill/sweep/aggregate.py",
           "[{self.low:.3f}, {self.high:.3f}]",
           "[{self.high:.3f}, {self.low:.3f}]",
           ("tests/sweep/test_sweep_intervals.py::test_summary_cells_are_each_metrics_interval_over_its_seeds",),
           "summary.md writes each interval high end first"),
    Mutant("accelerate-ci-over-all-ratios", "come_distill/accelerate/report.py",
           'row[key], row[f"{key}_ci"] = mean_ci(m.get(key, math.nan) for m in ms)',
           'row[key] = mean_ci(m.get(key, math.nan) for m in ms)[0]\n'
           '            row[f"{key}_ci"] = mean_ci(m.get(key, math.nan) for m in measurements\n'
           '                                       if m["scorer"] == scorer and m["group"] == group)[1]',
           ("tests/accelerate/test_accelerate_intervals.py::test_each_rows_interval_is_over_its_own_segments",),
           "a (scorer, p) row's interval is taken over the segments of every ratio of the scorer"),
    Mutant("accelerate-summary-every-table-vs-dense", "come_distill/accelerate/report.py",
           "*_details(in_group, ref)]",
           '*_details(in_group, "vs_dense")]',
           ("tests/accelerate/test_accelerate_intervals.py::test_summary_tables_show_each_references_own_values",),
           "summary.md's ground-truth tables show the errors against the dense model"),
    Mutant("accelerate-figure-bars-halved", "come_distill/accelerate/figures.py",
           'half = [r[f"{error}_ci"] if math.isfinite',
           'half = [r[f"{error}_ci"] / 2 if math.isfinite',
           ("tests/accelerate/test_accelerate_intervals.py::test_figure_bars_are_each_points_own_interval",),
           "error_vs_speedup's bars are half the 95% interval (its half-width taken as the whole bar)"),
    Mutant("plan-tar-members-round-down", "come_distill/cache/formats/wds.py",
           "-(-size // _BLOCK) * _BLOCK",
           "size // _BLOCK * _BLOCK",
           ("tests/cache/test_plan_bytes.py::test_tar_shards_are_planned_to_the_byte",),
           "the plan rounds each tar member down to whole blocks (tar pads it up)"),
    Mutant("plan-ignores-bytes-at-out", "come_distill/cache/plan.py",
           'existing = sum(p.stat().st_size for p in Path(out).rglob("*") if p.is_file()) if Path(out).is_dir() else 0',
           "existing = 0",
           ("tests/cache/test_plan_bytes.py::test_a_resumed_build_plans_with_the_bytes_already_at_out",),
           "a resumed build's plan ignores what is already at --out and refuses a disk that holds the rest"),
    Mutant("online-repeat-replays-the-first-shuffle", "come_distill/training/online.py",
           "rng = random.Random(self.seed * 7919 + epoch * 31 + consumer)",
           "rng = random.Random(self.seed * 7919 + self.epoch * 31 + consumer)",
           ("tests/training/test_online_resume.py::test_every_repeat_pass_is_a_new_shuffle_of_all_segments",),
           "every repeat pass of the online source replays the first pass's order"),
    Mutant("cache-repeat-replays-the-first-shuffle", "come_distill/cache/stream.py",
           "rng = random.Random(self.seed * 7919 + epoch * 31 + self._consumer()[0])",
           "rng = random.Random(self.seed * 7919 + self.epoch * 31 + self._consumer()[0])",
           ("tests/training/test_online_resume.py::test_repeat_passes_follow_the_cache_streams_order",),
           "every repeat pass of the cache stream replays the first pass's sample order"),
    Mutant("online-resume-ignores-accumulation", "come_distill/training/online.py",
           "return trainer.global_step * trainer.accumulate_grad_batches if trainer is not None else 0",
           "return trainer.global_step if trainer is not None else 0",
           ("tests/training/test_online_resume.py::"
            "test_a_resumed_online_fit_under_accumulation_reads_on_where_it_stopped",),
           "a resumed online fit skips one batch per optimiser step, reading accumulated batches again"),
    Mutant("cache-resume-ignores-accumulation", "come_distill/training/datamodule.py",
           "return trainer.global_step * trainer.accumulate_grad_batches if trainer is not None else 0",
           "return trainer.global_step if trainer is not None else 0",
           ("tests/cache/test_remote_resume.py::"
            "test_a_fit_from_the_url_resumed_under_accumulation_ends_as_the_uninterrupted",
            "tests/training/test_determinism.py::test_batch_ring_trains_to_the_same_weights_and_resumes"),
           "a resumed fit from a cache (a URL, the batch ring) skips a batch per step, reading accumulated ones again"),
    Mutant("upload-keeps-any-shard-that-exists", "come_distill/cache/remote.py",
           'same = size == entry["bytes"] and (',
           "same = size is not None or (",
           ("tests/cache/test_remote_resume.py::"
            "test_a_cut_upload_resumes_through_the_command_and_sends_the_half_shard_again",),
           "a resumed upload keeps a half-sent remote shard because it exists"),
    Mutant("card-text-names-the-block-index", "come_distill/predictor/model.py",
           'after encoder layer {{ layer | default("?", true) }}',
           'after encoder layer {{ (layer - 1) if layer else "?" }}',
           ("tests/export/test_card_text.py::test_the_whole_model_card_says_what_was_trained",),
           "the model card's text names the 0-based block index, its table the layer"),
    Mutant("card-loss-row-shows-the-target", "come_distill/predictor/model.py",
           '| loss | {{ loss | default("not recorded", true) }} |',
           '| loss | {{ target | default("not recorded", true) }} |',
           ("tests/export/test_card_text.py::test_the_whole_model_card_says_what_was_trained",),
           "the model card's loss row shows the confidence target"),
    Mutant("come-config-activation-exp", "come_distill/predictor/model.py",
           '"predictor_active": "expp1",',
           '"predictor_active": "exp",',
           ("tests/export/test_card_text.py::test_the_come_config_holds_the_run_in_the_reference_names_and_types",),
           "the Co-Me config.json names another activation than the predictor's expp1 (nothing reads it back)"),
    # ---- issue 32: shipped names, file modes, the model card ----
    Mutant("atomic-write-keeps-the-writers-mode", "come_distill/common/files.py",
           "        os.chmod(tmp, new_file_mode())\n",
           "",
           ("tests/export/test_export_files.py::test_every_file_of_every_format_has_the_mode_of_a_new_file",),
           "an exported predictor.safetensors keeps safetensors' 0600 where the folder's other files are 0644"),
    Mutant("sweep-parses-config-names-unresolved", "come_distill/sweep/grid.py",
           "parser.parse_args(resolve_config_args(run.args))",
           "parser.parse_args(run.args)",
           ("tests/sweep/test_sweep_names.py::test_a_config_name_and_a_grid_make_their_runs_under_sweeps_config",),
           "come-sweep --config tiny looks for a file tiny in the working folder"),
    Mutant("predictor-names-unresolved", "come_distill/predictor/io.py",
           "    path = resolve_predictor(path)",
           "    path = Path(path)",
           ("tests/test_adoption_wheel.py::test_predictors_resolve_by_name_from_any_folder",),
           "load_predictor (and --predictor) does not know the shipped predictor's name"),
    Mutant("card-licence-of-the-project-for-every-teacher", "come_distill/predictor/card.py",
           "licence = WEIGHT_LICENCES.get(weights)",
           "licence = PROJECT_LICENCE",
           ("tests/export/test_export_files.py::test_the_card_carries_the_terms_of_the_teachers_weights",),
           "a predictor distilled from VGGT-1B is carded Apache-2.0"),
    Mutant("card-keeps-local-paths", "come_distill/predictor/card.py",
           '"training_data": public_text(record.provenance.data)',
           '"training_data": record.provenance.data',
           ("tests/export/test_export_files.py::test_the_card_carries_the_terms_of_the_teachers_weights",),
           "the published model card names the trainer's absolute data path"),
    Mutant("deployed-metadata-lacks-predictor-arguments", "come_distill/export/deploy.py",
           "meta = json.dumps(record.to_info() | {k: model.config[k] for k in PREDICTOR_KEYS})",
           'meta = json.dumps(record.to_info() | {"in_dim": model.config["in_dim"]})',
           ("tests/export/test_card_text.py::test_deployed_files_carry_the_whole_record_and_the_predictor_arguments",),
           "TorchScript and ONNX files record in_dim but not the other predictor arguments"),
    Mutant("pi3-points-xy-not-times-z", "come_distill/backbones/pi3.py",
           "local_points = torch.cat((xy * z, z), dim=-1)",
           "local_points = torch.cat((xy, z), dim=-1)",
           ("tests/backbones/test_pi3_points.py",),
           "Pi3's public points keep the rays' x and y, not multiplied by the depth z (also: the golden test)"),
    Mutant("resize-bilinear", "come_distill/sources/images.py",
           "RESAMPLE = Image.Resampling.BICUBIC",
           "RESAMPLE = Image.Resampling.BILINEAR",
           ("tests/sources/test_preprocess_reference.py",),
           "frames are resized bilinear, not bicubic as the reference preprocessing"),
    Mutant("thumbnail-from-the-source-frame", "come_distill/sources/images.py",
           "thumbs.append(_cover_crop(crop, self.thumb_size))",
           "thumbs.append(_cover_crop(rgb, self.thumb_size))",
           ("tests/sources/test_preprocess_reference.py::"
            "test_dataset_frames_and_thumbnails_from_disk_are_the_reference",),
           "thumbnails are cut from the source frame, not from the cropped frame the model saw"),
    Mutant("unit-float-over-256", "come_distill/sources/images.py",
           "return images.to(torch.float32).div_(255)",
           "return images.to(torch.float32).div_(256)",
           ("tests/sources/test_preprocess_reference.py",),
           "frames reach the teacher divided by 256, white short of 1"),
    Mutant("masks-cli-ignores-group", "come_distill/evaluation/masks_cli.py",
           "render_segment(shown, conf, scores, settings.ratios, settings.group, not settings.no_teacher,",
           "render_segment(shown, conf, scores, settings.ratios, (3, 3), not settings.no_teacher,",
           ("tests/evaluation/test_masks_outputs.py::"
            "test_masks_csv_holds_each_frames_and_its_segments_iou_at_the_asked_ratio_and_group",),
           "come-masks draws and scores 3x3 groups whatever --group says"),
    Mutant("masks-confidence-map-inverted", "come_distill/evaluation/masks_cli.py",
           "ranks = conf.flatten().argsort().argsort().float()",
           "ranks = (-conf).flatten().argsort().argsort().float()",
           ("tests/evaluation/test_masks_outputs.py::test_every_panel_of_every_picture_shows_what_it_names",),
           "come-masks' confidence panel is bright where the teacher is least confident"),
    Mutant("sha256-of-the-first-chunk-only", "come_distill/common/hashing.py",
           "while block := f.read(chunk):",
           "if block := f.read(chunk):",
           ("tests/common/test_hashing.py::"
            "test_a_manifest_records_the_sha256_of_its_shards_and_of_the_teachers_checkpoint",),
           "a file's sha256 covers only its first 4 MiB (the teacher checkpoint's recorded hash is wrong)"),
    Mutant("synthetic-rotation-transposed", "come_distill/demo/synthetic/scene.py",
           "            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],\n        ]\n    )\n",
           "            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],\n        ]\n    ).T\n",
           ("tests/demo/test_synthetic_poses.py",),
           "the generated scenes are rendered with the inverse of the rotation pose_left.txt records"),
    # ---- issue 30: the dispersion scorers, the depth bounds, combined scorers, their cost ---------------------
    Mutant("dispersion-edge-block-counts-whole", "come_distill/evaluation/baselines.py",
           "means = sums / count.reshape(rows, bh, cols, bw).sum(dim=(1, 3))[..., None]",
           "means = sums / (bh * bw)",
           ("tests/evaluation/test_dispersion.py::"
            "test_dispersion_equals_its_definition_and_is_constant_over_each_group",),
           "a block at the grid's edge is averaged as if it held a whole group"),
    Mutant("dispersion-cosine-to-the-frame-mean", "come_distill/evaluation/baselines.py",
           "spread = 1.0 - F.cosine_similarity(tokens, mean, dim=-1)",
           "spread = 1.0 - F.cosine_similarity(tokens, tokens.mean(dim=(2, 3), keepdim=True), dim=-1)",
           ("tests/evaluation/test_dispersion.py::"
            "test_dispersion_equals_its_definition_and_is_constant_over_each_group",),
           "the cosine dispersion compares the tokens with the frame's mean, not their group's"),
    Mutant("roughness-is-a-variance", "come_distill/evaluation/baselines.py",
           "return variance[..., 0][..., ::patch, ::patch].sqrt()",
           "return variance[..., 0][..., ::patch, ::patch]",
           ("tests/evaluation/test_dispersion.py::"
            "test_depth_smoothness_equals_its_definition_and_the_worst_bound_is_its_negative",),
           "the smoothness bound ranks the variance of log depth, not its standard deviation"),
    Mutant("ranks-break-ties-low", "come_distill/evaluation/baselines.py",
           "return ((below + through - 1).float()",
           "return ((below + below).float()",
           ("tests/evaluation/test_dispersion.py::test_ranks_written_out",),
           "tied scores take the lowest rank, not their mean rank"),
    Mutant("combined-ranks-patches", "come_distill/evaluation/baselines.py",
           "means = [group_scores(scores.float(), group) for scores in (first, second)]",
           "means = [scores.float()[..., : (scores.shape[-2] // gh) * gh : gh, : (scores.shape[-1] // gw) * gw : gw]"
           " for scores in (first, second)]",
           ("tests/evaluation/test_dispersion.py::"
            "test_a_combined_scorer_is_the_weighted_mean_of_its_parts_group_ranks",),
           "a combined scorer ranks one patch of each group, not the group's mean"),
    Mutant("scorer-cost-without-elementwise-flops", "come_distill/accelerate/scorers.py",
           "self.gflops = (counted + self.entry.uncounted_flops(tuple(features.shape))) / 1e9",
           "self.gflops = counted / 1e9",
           ("tests/accelerate/test_scorer_cost.py::"
            "test_each_scorer_costs_its_counted_and_hand_counted_flops_and_its_time",),
           "the dispersion scorers' cost leaves out the elementwise work the FLOP counter does not see"),
    # ---- issue 28, clusters 1-3: come-accelerate's report recomputed, non-square groups, pick/drop defined -----
    Mutant("theory-skips-a-merged-encoder-block", "come_distill/merging/vggt.py",
           "after = trailing_block_indices(layer, len(encoder.blocks))",
           "after = trailing_block_indices(layer + 1, len(encoder.blocks))",
           ("tests/accelerate/test_report_recomputed.py::test_flop_theory_is_exact_block_by_block",),
           "VGGT's FLOP schedule leaves out the first encoder block after the merge (a 5% tolerance hid it)"),
    Mutant("theory-skips-the-last-decoder-block", "come_distill/merging/pi3.py",
           "for i, block in enumerate(model.decoder)",
           "for i, block in enumerate(model.decoder[:-1])",
           ("tests/accelerate/test_report_recomputed.py::test_flop_theory_is_exact_block_by_block",),
           "Pi3's FLOP schedule leaves out its last decoder block"),
    Mutant("theory-global-attention-per-frame", "come_distill/accelerate/theory.py",
           "segments = lengths.sum(dim=-1) + extra",
           "segments = lengths.flatten()",
           ("tests/accelerate/test_report_recomputed.py::test_flop_theory_is_exact_block_by_block",),
           "the FLOP theory prices global attention as frame attention"),
    Mutant("theory-without-the-scorer", "come_distill/accelerate/theory.py",
           "return dense_flops - saved + count_flops(lambda: scorer(merged.features))",
           "return dense_flops - saved",
           ("tests/accelerate/test_report_recomputed.py::test_flop_theory_is_exact_block_by_block",),
           "the FLOP theory leaves out the scorer's FLOPs"),
    Mutant("flops-counted-on-another-draw", "come_distill/accelerate/run.py",
           "merged_flops = count_flops(lambda: run_merged(teacher, images, measured, merge, layer=layer))",
           "merged_flops = count_flops(lambda: run_merged(teacher, images, scorer, merge, layer=layer))",
           ("tests/accelerate/test_report_recomputed.py::"
            "test_flop_ratio_and_theory_equal_the_blocks_counted_one_by_one",),
           "a random scorer's FLOPs are counted on another draw's mask than the measured (and theorised) one"),
    Mutant("timing-never-alternates", "come_distill/accelerate/cost.py",
           "for name in names if index % 2 == 0 else reversed(names):",
           "for name in names:",
           ("tests/accelerate/test_report_recomputed.py::test_interleaved_schedule_and_paired_ratio_by_hand",
            "tests/accelerate/test_report_recomputed.py::test_timing_alternates_its_order_and_drops_the_warm_up"),
           "dense always runs before merged in the timing rounds"),
    Mutant("timing-counts-the-warm-up", "come_distill/accelerate/cost.py",
           "if index >= warmup:",
           "if index >= 0:",
           ("tests/accelerate/test_report_recomputed.py::test_interleaved_schedule_and_paired_ratio_by_hand",
            "tests/accelerate/test_report_recomputed.py::test_every_results_csv_column_recomputed"),
           "the warm-up rounds are timed too"),
    Mutant("speedup-ratio-of-medians", "come_distill/accelerate/cost.py",
           "return statistics.median(a / b for a, b in zip(numerator, denominator, strict=True))",
           "return statistics.median(numerator) / statistics.median(denominator)",
           ("tests/accelerate/test_report_recomputed.py::test_interleaved_schedule_and_paired_ratio_by_hand",),
           "the speedup is the ratio of the median times, not the median of the paired ratios"),
    Mutant("speedup-reciprocal", "come_distill/accelerate/run.py",
           "speedup=paired_ratio(d, m)",
           "speedup=paired_ratio(m, d)",
           ("tests/accelerate/test_report_recomputed.py::test_every_results_csv_column_recomputed",),
           "the speedup is reported as merged / dense time"),
    Mutant("merged-ms-mean", "come_distill/accelerate/run.py",
           "merged_ms=1e3 * statistics.median(m)",
           "merged_ms=1e3 * statistics.fmean(m)",
           ("tests/accelerate/test_report_recomputed.py::test_every_results_csv_column_recomputed",),
           "merged_ms is the mean of the rounds, not their median"),
    Mutant("timing-ignores-repeats", "come_distill/accelerate/run.py",
           "cfg.timing_repeats, device, cfg.timing_warmup)",
           "1, device, cfg.timing_warmup)",
           ("tests/accelerate/test_report_recomputed.py::test_timing_alternates_its_order_and_drops_the_warm_up",),
           "--timing-repeats is ignored: one timed round"),
    Mutant("accelerate-random-seed-ignored", "come_distill/evaluation/scorers.py",
           "gen = torch.Generator().manual_seed(options.seed)",
           "gen = torch.Generator().manual_seed(0)",
           ("tests/accelerate/test_report_recomputed.py::test_the_random_scorer_draws_from_the_seed",),
           "come-accelerate's random scorer ignores --seed"),
    Mutant("accelerate-cli-seed-dropped", "come_distill/accelerate/run.py",
           "make_scorer(name, cfg.seed, setup.predictor, setup.device)",
           "make_scorer(name, 0, setup.predictor, setup.device)",
           ("tests/accelerate/test_report_recomputed.py::test_the_random_scorer_draws_from_the_seed",),
           "come-accelerate --seed never reaches the run"),
    Mutant("depth-zero-is-valid", "come_distill/accelerate/depth.py",
           "inside = (reference > 0) & (reference < max_depth)",
           "inside = (reference >= 0) & (reference < max_depth)",
           ("tests/accelerate/test_report_recomputed.py::test_depth_zero_and_max_depth_are_not_valid_by_hand",
            "tests/accelerate/test_report_recomputed.py::test_every_segments_csv_value_recomputed"),
           "a reference depth of 0 (a missing value in many datasets) counts as valid"),
    Mutant("truth-zero-is-valid", "come_distill/accelerate/depth.py",
           "truth_valid = None if truth is None else valid_depth(truth, max_depth)",
           "truth_valid = None",
           ("tests/accelerate/test_report_recomputed.py::test_every_segments_csv_value_recomputed",),
           "errors against the dense model count the pixels whose true depth is missing (0)"),
    Mutant("merged-share-of-groups", "come_distill/accelerate/run.py",
           '"merged_share": float(out.patch_mask.float().mean())',
           '"merged_share": float(out.mask.float().mean())',
           ("tests/accelerate/test_report_recomputed.py::test_every_segments_csv_value_recomputed",),
           "merged_share is the share of groups merged, not of patches (the remainders left out)"),
    Mutant("dense-vs-gt-of-the-merged-depth", "come_distill/accelerate/depth.py",
           '(("vs_gt", depth), ("dense_vs_gt", dense))',
           '(("vs_gt", depth), ("dense_vs_gt", depth))',
           ("tests/accelerate/test_report_recomputed.py::test_every_segments_csv_value_recomputed",),
           "dense_vs_gt measures the merged depth against the truth"),
    Mutant("error-interval-normal", "come_distill/accelerate/report.py",
           "half_width(statistics.stdev(finite), len(finite))",
           "1.959963984540054 * statistics.stdev(finite) / math.sqrt(len(finite))",
           ("tests/accelerate/test_report_recomputed.py::test_every_results_csv_column_recomputed",),
           "the depth errors' 95% half-width takes the normal quantile, not Student's t"),
    Mutant("summary-tables-all-vs-dense", "come_distill/accelerate/report.py",
           'mean_pm(row, f"{ref}_{m}_{s}")',
           'mean_pm(row, f"vs_dense_{m}_{s}")',
           ("tests/accelerate/test_report_recomputed.py::test_summary_cells_recomputed",),
           "every table of summary.md shows the errors against the dense model"),
    Mutant("pick-centre-row-stride", "come_distill/merge/packing.py",
           "reduced = flat[self.groups[:, (gh // 2) * gw + gw // 2]]",
           "reduced = flat[self.groups[:, (gh // 2) * gh + gw // 2]]",
           ("tests/merging/test_groups_nonsquare.py::test_pick_keeps_the_centre_token_by_hand",),
           "pick mode's centre takes the group height as the row stride (the same token for square groups)"),
    Mutant("remainder-sides-swapped", "come_distill/merge/packing.py",
           "inside[: h // gh * gh, : w // gw * gw] = True",
           "inside[: h // gw * gw, : w // gh * gh] = True",
           ("tests/merging/test_groups_nonsquare.py::test_packed_layout_and_split_equal_the_loop",),
           "the edge patches that form no group are found with the group sides swapped"),
    Mutant("members-sides-swapped", "come_distill/merge/packing.py",
           "return index.reshape(rows, gh, cols, gw).permute(0, 2, 1, 3).reshape(rows * cols, gh * gw)",
           "return index.reshape(rows, gw, cols, gh).permute(0, 2, 1, 3).reshape(rows * cols, gh * gw)",
           ("tests/merging/test_groups_nonsquare.py::test_packed_layout_and_split_equal_the_loop",),
           "a group's members are read with the group sides swapped"),
    Mutant("patch-mask-sides-swapped", "come_distill/merge/rule.py",
           "patches = mask.repeat_interleave(gh, dim=-2).repeat_interleave(gw, dim=-1)",
           "patches = mask.repeat_interleave(gw, dim=-2).repeat_interleave(gh, dim=-1)",
           ("tests/evaluation/test_masks_nonsquare.py::test_patch_mask_of_one_non_square_group_by_hand",),
           "the patch-mask expansion swaps the two group sides"),
    Mutant("group-scores-rows-by-width", "come_distill/merge/rule.py",
           "    rows, cols = h // gh, w // gw\n    blocks = scores",
           "    rows, cols = h // gw, w // gh\n    blocks = scores",
           ("tests/evaluation/test_masks_nonsquare.py::test_group_means_and_patch_masks_equal_the_loops",),
           "group means count the block rows by the group width"),
    Mutant("iou-metric-group-reversed", "come_distill/evaluation/metrics.py",
           "self.group = tuple(group)",
           "self.group = tuple(group)[::-1]",
           ("tests/evaluation/test_masks_nonsquare.py::test_iou_metric_equals_the_loop_masks_and_their_iou",),
           "MergeMaskIoU reads g_h x g_w as g_w x g_h"),
    Mutant("evaluate-scorer-default-group", "come_distill/evaluation/evaluate.py",
           "metrics = ScorerMetrics(ratios, group)",
           "metrics = ScorerMetrics(ratios)",
           ("tests/evaluation/test_masks_nonsquare.py::"
            "test_a_scorer_and_the_baselines_over_a_cache_at_a_non_square_group",),
           "a scorer over a cache is always evaluated at 3x3 groups"),
    Mutant("baselines-at-3x3", "come_distill/evaluation/evaluate.py",
           "make_scorer(name, seed), ratios, group)",
           "make_scorer(name, seed), ratios)",
           ("tests/evaluation/test_masks_nonsquare.py::"
            "test_a_scorer_and_the_baselines_over_a_cache_at_a_non_square_group",),
           "the baselines are always evaluated at 3x3 groups"),
    Mutant("come-masks-drawn-at-3x3", "come_distill/evaluation/masks_cli.py",
           "patch = {k: expand_mask_to_patches(m, grid, group)[0] for k, m in masks.items()}",
           "patch = {k: expand_mask_to_patches(m, grid)[0] for k, m in masks.items()}",
           ("tests/evaluation/test_masks_nonsquare.py::test_come_masks_pictures_show_the_loop_masks",),
           "come-masks' pictures draw the patches of 3x3 groups whatever group the masks have"),
    Mutant("accelerate-group-option-swapped", "come_distill/common/cli.py",
           "    return int(match[1]), int(match[2])\n",
           "    return int(match[2]), int(match[1])\n",
           ("tests/evaluation/test_masks_nonsquare.py::test_group_options_read_height_then_width",),
           "come-accelerate --group 2x3 runs 3x2 groups"),
    Mutant("sweep-evaluation-at-the-runs-group", "come_distill/sweep/scoring.py",
           'settings["target"], scorer, ratios, group)',
           'settings["target"], scorer, ratios, tuple(settings["group"]))',
           ("tests/evaluation/test_masks_nonsquare.py::"
            "test_sweep_evaluation_at_a_non_square_group_without_retraining",),
           "come-sweep evaluate --group scores a checkpoint at the group its run trained with"),
    Mutant("drop-fill-skips-final-norm", "come_distill/merging/runtime.py",
           "return norm(tokens) if self.drops else None",
           "return tokens if self.drops else None",
           ("tests/merging/test_modes_defined.py::test_mode_equals_its_definition_on_the_dense_blocks",),
           "a dropped token keeps its layer-L value without the encoder's final norm (VGGT, Pi3)"),
    Mutant("mapanything-drop-info-fill-unnormed", "come_distill/merging/mapanything.py",
           "info_fill = sharing.norm(model.info_tokens(x[:, :1], patches, frames))",
           "info_fill = model.info_tokens(x[:, :1], patches, frames)",
           ("tests/merging/test_modes_defined.py::test_mode_equals_its_definition_on_the_dense_blocks",),
           "MapAnything's dropped tokens reach the DPT without the info-sharing norm (both backends agree on it)"),
    Mutant("mapanything-drop-fill-skips-fusion-norm", "come_distill/merging/mapanything.py",
           "patches = model.fusion_norm_layer(vit.norm(x[:, 1:]))",
           "patches = vit.norm(x[:, 1:])",
           ("tests/merging/test_modes_defined.py::test_mode_equals_its_definition_on_the_dense_blocks",),
           "MapAnything's dropped tokens skip the fusion norm"),
    Mutant("da3-drop-fill-normed-twice", "come_distill/merging/da3.py",
           "fill = merger.dropped_values(x, nn.Identity())",
           "fill = merger.dropped_values(x, model.encoder.norm)",
           ("tests/merging/test_modes_defined.py::test_da3_mode_equals_its_definition_on_the_dense_blocks",),
           "DA3's dropped tokens are normed before the head's input norms them again"),
    Mutant("pick-averages", "come_distill/merge/packing.py",
           'if self.mode == "merge":',
           'if self.mode != "drop":',
           ("tests/merging/test_modes_defined.py::test_mode_equals_its_definition_on_the_dense_blocks",),
           "pick mode packs its group's mean (and mean position), not its centre token"),
    Mutant("pick-weight-one", "come_distill/merge/packing.py",
           "weights[group_positions] = float(size)",
           'weights[group_positions] = float(size) if mode == "merge" else 1.0',
           ("tests/merging/test_modes_defined.py::test_mode_equals_its_definition_on_the_dense_blocks",),
           "a picked token weighs 1 in attention, not the G tokens it stands for"),
    Mutant("resume-dirpath-as-written", "come_distill/training/checkpoints.py",
           "saved != self.dirpath and same_folder(saved, self.dirpath)",
           "saved != self.dirpath and saved == self.dirpath",
           ("tests/training/test_resume_bookkeeping.py::"
            "test_sigkill_twice_then_resume_keeps_one_run_folder_one_best_and_the_last_step",),
           "a resumed fit under a relative root drops its best k (Lightning's string compare): two best-*.ckpt, "
           "last-v1.ckpt"),
    Mutant("last-step-unsaved", "come_distill/training/checkpoints.py",
           "-> None:\n        self._save_last_step(trainer)\n",
           "-> None:\n        super().on_train_end(trainer, pl_module)\n",
           ("tests/training/test_resume_bookkeeping.py::"
            "test_the_final_step_is_saved_and_a_finished_run_resumes_to_nothing_to_do",),
           "last.ckpt holds the last validated step, not the last one: a resume redoes the steps after it"),
    Mutant("sigterm-exits-0", "come_distill/training/cli.py",
           "raise SystemExit(TERMINATED) from None",
           "raise",
           ("tests/training/test_resume_bookkeeping.py::"
            "test_sigterm_saves_the_step_it_ends_at_exits_143_and_resumes_to_the_same_weights",),
           "come-train ended by SIGTERM exits 0, as a finished run"),
    Mutant("exif-ignored", "come_distill/sources/images.py",
           "to_rgb(ImageOps.exif_transpose(img))",
           "to_rgb(img)",
           ("tests/sources/test_exif.py",),
           "a phone photo's EXIF orientation is ignored: the teacher sees it sideways"),
    Mutant("truth-aspect-one-sided", "come_distill/accelerate/data.py",
           "if h * width != w * height:",
           "if h * width < w * height:",
           ("tests/accelerate/test_hostile_values.py::"
            "test_a_depth_map_of_another_aspect_ratio_is_refused_naming_the_file",),
           "a depth map taller than its frame's aspect ratio is stretched onto it and compared misaligned"),
    # ---- this session: sweeps on remote caches, the swept-value figure, the manifest's mode ----
    Mutant("sweep-resolves-a-cache-url-as-a-path", "come_distill/sweep/grid.py",
           "return str(cache_dir) if is_url(cache_dir) else str(Path(cache_dir).resolve())",
           "return str(Path(cache_dir).resolve())",
           ("tests/sweep/test_sweep_remote_cache.py",),
           "come-sweep on an http:// or s3:// cache trains its runs, then looks for the cache at <cwd>/http:/..."),
    Mutant("value-figure-bars-of-the-first-seed", "come_distill/sweep/plots.py",
           "cells = [aggregate([e.metrics for e in es], ratios) for _, es in points]",
           "cells = [aggregate([es[0].metrics], ratios) for _, es in points]",
           ("tests/sweep/test_sweep_figures.py::test_a_numeric_grid_key_gets_iou_against_its_values",),
           "iou_vs_KEY.png draws each value's first seed, not the mean and interval over its seeds"),
    Mutant("value-figure-unsorted", "come_distill/sweep/plots.py",
           "points = sorted((float(es[0].run.values[key]), es) for es in variants(entries, group).values())",
           "points = [(float(es[0].run.values[key]), es) for es in variants(entries, group).values()]",
           ("tests/sweep/test_sweep_figures.py::test_a_numeric_grid_key_gets_iou_against_its_values",),
           "iou_vs_KEY.png joins the values in grid order, a zigzag when the grid is not sorted"),
    Mutant("manifest-private-mode", "come_distill/cache/manifest.py",
           '    write_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\\n", sync=True)',
           '    write_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\\n", sync=True)\n    path.chmod(0o600)',
           ("tests/cache/test_cache_io.py::test_round_trip_keeps_every_field",),
           "manifest.json is 0600 where its shards are 0644: a cache shared on a server is unreadable to the group"),
    Mutant("export-teacher-overwrites-the-record", "come_distill/predictor/record.py",
           "found = compare(record, actual, (*TEACHER_FIELDS, \"feature_dim\"))\n    if found.differ:",
           "found = compare(record, actual, (*TEACHER_FIELDS, \"feature_dim\"))\n    if False:",
           ("tests/export/test_export_teacher.py",),
           "come-export --teacher writes another teacher over the one a file records"),
    Mutant("command-warnings-with-python-s-source-line", "come_distill/common/errors.py",
           "        with command_warnings(prog):\n            return body(args) or 0",
           "        return body(args) or 0",
           ("tests/common/test_hostile_cli_errors.py",),
           "a command's warnings show Python's file, line and source of the call that warned"),
    Mutant("sweep-evaluate-reads-runs-where-they-were-recorded", "come_distill/sweep/cli.py",
           'runs = [replace(run, dir=args.sweep / "runs" / run.name) for run in recorded]',
           "runs = recorded",
           ("tests/sweep/test_sweep_elsewhere.py",),
           "come-sweep evaluate from another folder than the sweep ran in finds none of its runs"),
    Mutant("lightning-noise-for-callers-with-args", "come_distill/training/cli.py",
           '            warnings.filterwarnings("ignore", message="LightningCLI\'s args parameter is intended")\n',
           "",
           ("tests/training/test_hostile_training.py::test_a_caller_with_its_own_argv_gets_no_lightning_noise",),
           "come-quickstart and every sweep worker print LightningCLI's warning about args and sys.argv"),
    Mutant("bad-flags-with-the-usage-block", "come_distill/common/cli.py",
           'raise UsageError(f"{message} ({self.prog} --help lists the flags)")',
           "super().error(message, *args, **kwargs)  # type: ignore[misc]",
           ("tests/common/test_hostile_cli_errors.py::test_a_bad_flag_is_two_lines_without_the_usage_block",),
           "a bad flag prints argparse's usage block and its own line, not the commands' two lines"),
)


def tree_files(root: Path) -> list[Path]:
    """Tracked and untracked-but-not-ignored files of the checkout (what a commit of it would hold), relative."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=root,
                         check=True, capture_output=True).stdout
    return [Path(p) for p in out.decode().split("\0") if p and (root / p).is_file()]


def make_scratch(base: Path, source: Path, files: list[Path]) -> Path:
    """A copy of `source`'s files at base/main (the test data included: tests/data); returns base/main."""
    tree = base / "main"
    for rel in files:
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source / rel, tree / rel)
    return tree


class SnippetError(Exception):
    """A mutant's original text is not in its file exactly once."""


def apply(mutant: Mutant, tree: Path) -> None:
    """Plant the mutant in `tree`; raise SnippetError unless its original occurs exactly once."""
    path = tree / mutant.file
    if not path.is_file():
        raise SnippetError(f"{mutant.file} does not exist")
    text = path.read_text()
    count = text.count(mutant.original)
    if count != 1:
        raise SnippetError(f"its snippet occurs {count} times in {mutant.file} (expected once): update the table")
    path.write_text(text.replace(mutant.original, mutant.replacement))


def pytest_env(tree: Path) -> dict[str, str]:
    """The scratch tree first on the path (ahead of the editable install), one thread, no network."""
    return {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
            "PYTHONDONTWRITEBYTECODE": "1"}


def run_pytest(tree: Path, tests: list[str], timeout: float) -> tuple[int | None, float, str]:
    """(exit code or None on timeout, seconds, output) of one single-process pytest run, stopping at a failure."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-o", "addopts=",
           f"--basetemp={tree.parent / 'pytest'}", *tests]
    start = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=tree, env=pytest_env(tree), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        output, _ = proc.communicate(timeout=timeout)
        code: int | None = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole session: pytest and whatever it started
        output, _ = proc.communicate()
        code = None
    return code, time.monotonic() - start, output


def check_imports_scratch(tree: Path) -> None:
    """Fail unless python in the scratch tree imports come_distill from the scratch tree."""
    out = subprocess.run([sys.executable, "-c", "import come_distill; print(come_distill.__file__)"], cwd=tree,
                         env=pytest_env(tree), capture_output=True, text=True, check=True).stdout.strip()
    if not Path(out).resolve().is_relative_to(tree.resolve()):
        sys.exit(f"error: the scratch tree imports come_distill from {out}, not from {tree}")


@dataclass
class Outcome:
    """What became of one mutant."""

    mutant: Mutant
    status: str  # caught, survived, not-applicable, error, timeout
    seconds: float = 0.0
    detail: str = ""


def run_mutant(mutant: Mutant, source: Path, files: list[Path], timeout: float, logs: Path, keep: bool) -> Outcome:
    """Plant one mutant in its own scratch copy and run its tests there."""
    base = Path(tempfile.mkdtemp(prefix=f"come-mutant-{mutant.name}-"))
    try:
        tree = make_scratch(base, source, files)
        try:
            apply(mutant, tree)
        except SnippetError as err:
            return Outcome(mutant, "not-applicable", detail=str(err))
        code, seconds, output = run_pytest(tree, list(mutant.tests), timeout)
        (logs / f"{mutant.name}.log").write_text(output)
        status = {0: "survived", 1: "caught", None: "timeout"}.get(code, "error")
        detail = "" if status == "caught" else f"pytest exit {code}; log {logs / (mutant.name + '.log')}"
        return Outcome(mutant, status, seconds, detail)
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)


def baseline(mutants: list[Mutant], source: Path, files: list[Path], timeout: float, logs: Path) -> None:
    """Run the union of the selections on the unmutated tree; exit 2 if it fails (a 'caught' would mean nothing)."""
    if any(arg.startswith("-") for m in mutants for arg in m.tests):
        sys.exit("error: the baseline unions test selections; use node ids or files in MUTANTS, not options")
    tests = list(dict.fromkeys(arg for m in mutants for arg in m.tests))
    base = Path(tempfile.mkdtemp(prefix="come-mutant-baseline-"))
    try:
        tree = make_scratch(base, source, files)
        check_imports_scratch(tree)
        code, seconds, output = run_pytest(tree, tests, timeout * 3)
        (logs / "baseline.log").write_text(output)
        print(f"baseline: {len(tests)} selections on the unmutated tree, exit {code}, {seconds:.0f} s", flush=True)
        if code != 0:
            sys.exit(f"error: the unmutated tree fails its own selections; see {logs / 'baseline.log'}")
    finally:
        shutil.rmtree(base, ignore_errors=True)


def table(outcomes: list[Outcome]) -> str:
    """The summary as a Markdown table."""
    rows = [("mutant", "file", "status", "s", "tests")]
    for o in outcomes:
        rows.append((o.mutant.name, o.mutant.file.removeprefix("come_distill/"), o.status, f"{o.seconds:.0f}",
                     " ".join(t.removeprefix("tests/") for t in o.mutant.tests)))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(r[:4], widths)) + f" | {r[4]} |" for r in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|---|")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--only", action="append", default=[], metavar="NAME", help="run only these (repeatable)")
    parser.add_argument("--jobs", type=int, default=2, help="mutants run at once, each in its own scratch copy")
    parser.add_argument("--timeout", type=float, default=300, help="seconds per mutant's test run")
    parser.add_argument("--no-baseline", action="store_true", help="skip the run of the selections unmutated")
    parser.add_argument("--keep", action="store_true", help="keep the scratch copies (paths in the logs)")
    parser.add_argument("--logs", type=Path, help="folder for the pytest output of each mutant (default: a temp dir)")
    parser.add_argument("--tree", type=Path, default=ROOT, help="the git checkout to copy (default: this one)")
    args = parser.parse_args(argv)

    if args.list:
        for m in MUTANTS:
            print(f"{m.name:34} {m.file}\n{'':34} {m.bug}\n{'':34} -> {' '.join(m.tests)}")
        return 0
    names = {m.name for m in MUTANTS}
    unknown = [n for n in args.only if n not in names]
    if unknown:
        parser.error(f"unknown mutants {unknown}; see --list")
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only]
    logs = args.logs or Path(tempfile.mkdtemp(prefix="come-mutants-logs-"))
    logs.mkdir(parents=True, exist_ok=True)
    source = args.tree.resolve()
    files = tree_files(source)
    start = time.monotonic()
    if not args.no_baseline:
        baseline(chosen, source, files, args.timeout, logs)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = [pool.submit(run_mutant, m, source, files, args.timeout, logs, args.keep) for m in chosen]
        outcomes = []
        for future in futures:
            outcome = future.result()
            outcomes.append(outcome)
            note = f" ({outcome.detail})" if outcome.detail else ""
            print(f"{outcome.status:>14}  {outcome.mutant.name}  {outcome.seconds:.0f} s{note}", flush=True)
    print("\n" + table(outcomes))
    bad = [o for o in outcomes if o.status != "caught"]
    print(f"\n{len(outcomes) - len(bad)}/{len(outcomes)} caught in {time.monotonic() - start:.0f} s; logs in {logs}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
