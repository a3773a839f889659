"""Figure 8: what the cache buys. An ablation of N training runs done online against one cache build + N cached runs.

Each path runs for real through `come-train fit`: online (`OnlineDataModule`: frames decoded and the teacher
run every step, the teacher loaded by every run) and cached (`CacheDataModule` over a cache that `build_cache`
wrote, the teacher loaded once for the build). The runs of an ablation are independent and alike, so N runs
cost N times one run: online(N) = N x online run, cached(N) = build + N x cached run, timed side by side
(interleaved rounds). The crossover is the smallest N at which the cached total is the lower one. Twice:
the tiny teacher, and VGGT-1B's configuration with random weights at a size the CPU can run.

The projection for the reference recipe (2000 steps x 32 segments of 32 frames at 518, one GPU) scales the
measured per-segment VGGT-1B teacher time: measured at the recipe's segment on a GPU, and on a CPU from the
small measured segment by the ratio of the teacher's FLOPs (counted on the meta device). Online pays a teacher
forward per segment of every step; a cache pays one per distinct segment, once. Its storage is computed from
the patch grid and C: float16 features of one layer, float32 pooled confidence, uint8 thumbnails.
"""

from __future__ import annotations

import gc
import logging
import math
import statistics
import sys
import tempfile
import warnings
from pathlib import Path

import torch
from common import Result, interleaved, main, vggt_flops

from come_distill.backbones import build
from come_distill.backbones.vggt import VGGT, VGGTConfig
from come_distill.cache.builder import BuildConfig, build_cache
from come_distill.cache.reader import Cache
from come_distill.sources.images import default_thumb_size
from come_distill.demo.synthetic import generate_dataset
from come_distill.training.cli import come_train

ABLATION = (1, 4, 12)
RECIPE_STEPS, RECIPE_BATCH, RECIPE_FRAMES, RECIPE_SIZE, RECIPE_LAYER = 2000, 32, 32, 518, 15
ASSUMED_GPU_FLOPS = 400e12  # bf16, about 40% of an H100's dense peak: only for the labelled estimate
ONLINE = "come_distill.training.online.OnlineDataModule"
QUIET = ["--trainer.logger", "false", "--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary",
         "false", "--trainer.check_val_every_n_epoch", "null", "--trainer.limit_val_batches", "1",
         "--model.log_images", "0"]


class Setting:
    """One teacher at one size: the dataset, the steps of a training run and the flags both paths share."""

    def __init__(self, name: str, model: str, layer: int, frames: int, size: int, steps: int, batch: int,
                 options: dict, work: Path, device: torch.device) -> None:
        self.name, self.model, self.layer, self.frames, self.size = name, model, layer, frames, size
        self.steps, self.batch, self.options, self.work, self.device = steps, batch, options, work, device
        self.data = work / "data"
        self.cache = work / "cache"
        self.runs = 0

    def build(self) -> None:
        """Load the teacher and write the cache of every split (a fresh directory each time)."""
        self.runs += 1
        teacher = build(self.model, targets=["depth"], **self.options)
        build_cache(BuildConfig(data=self.data, out=self.work / f"cache{self.runs}", model=self.model,
                                layers=(self.layer,), image_size=(self.size, self.size), segment_length=self.frames,
                                workers=0, device=str(self.device)), teacher=teacher)
        self.cache = self.work / f"cache{self.runs}"

    def fit(self, data: list[str]) -> None:
        self.runs += 1
        args = ["fit", "--trainer.accelerator", "gpu" if self.device.type == "cuda" else "cpu",
                "--trainer.devices", "1", "--trainer.max_steps", str(self.steps), "--trainer.val_check_interval",
                str(self.steps), "--trainer.default_root_dir", str(self.work / f"run{self.runs}"),
                "--model.latent_dim", "64", "--model.num_pairs", "4096",
                *QUIET, *data, "--data.batch_size", str(self.batch), "--data.num_workers", "0"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            come_train(args)
        gc.collect()  # the run's teacher (online) goes before the next one is loaded

    def cached_run(self) -> None:
        self.fit(["--data.cache_dir", str(self.cache)])

    def online_run(self) -> None:
        options = "{" + ", ".join(f'"{k}": {str(v).lower()}' for k, v in self.options.items()) + "}"
        self.fit(["--data", ONLINE, "--data.data", str(self.data), "--data.model", self.model, "--data.layer",
                  str(self.layer), "--data.image_size", f"[{self.size}, {self.size}]", "--data.segment_length",
                  str(self.frames), "--data.teacher_options", options])


def crossover(build_s: float, cached_s: float, online_s: float) -> int | None:
    """Smallest N with build + N cached runs below N online runs (None when a cached run is no cheaper)."""
    saving = online_s - cached_s
    return math.floor(build_s / saving) + 1 if saving > 0 else None


def ablation(setting: Setting, rounds: int, warmup: int) -> Result:
    """Time the three parts side by side; the totals for N = 1, 4, 12 and the crossover."""
    setting.build()  # the cached runs of the first round read this cache
    times = interleaved({"build": setting.build, "cached": setting.cached_run, "online": setting.online_run},
                        rounds=rounds, device=setting.device, warmup=warmup)
    build_s, cached_s, online_s = (statistics.median(times[k]) for k in ("build", "cached", "online"))
    n = crossover(build_s, cached_s, online_s)
    cached = sum(Cache(setting.cache).splits.values())
    totals = "; ".join(f"N={k}: online {k * online_s:.1f} s, cache {build_s + k * cached_s:.1f} s" for k in ABLATION)
    return Result(
        f"8. what the cache buys: crossover N of online vs cache + N runs ({setting.name}, {setting.steps} steps x "
        f"{setting.batch} x {setting.frames}x{setting.size}x{setting.size})",
        f"N = {n}" if n is not None else "never",
        f"<= {ABLATION[-1]}",
        n is not None and n <= ABLATION[-1],
        f"one run online {online_s:.1f} s, cached {cached_s:.1f} s, cache build of {cached} segments {build_s:.1f} s "
        f"(median of {rounds}; a run reads {setting.steps * setting.batch} training segments and validates on one "
        f"batch); {totals}",
    )


def segment_seconds(frames: int, size: int, device: torch.device, rounds: int) -> float:
    """Median seconds of one VGGT-1B (random weights) depth-path forward over a segment, bf16 autocast on a GPU."""
    teacher = build("vggt", targets=["depth"], pretrained=False).to(device)
    images = torch.rand(1, frames, 3, size, size, device=device)

    def forward() -> None:
        with torch.inference_mode(), torch.autocast(device.type, torch.bfloat16, enabled=device.type == "cuda"):
            teacher(images, layers=[RECIPE_LAYER], targets=["depth"])

    return statistics.median(interleaved({"teacher": forward}, rounds=rounds, device=device)["teacher"])


def teacher_flops(frames: int, size: int) -> int:
    """FLOPs of VGGT-1B's cache path (aggregator with the encoder, depth head) over one segment."""
    with torch.device("meta"):
        model = VGGT(VGGTConfig(head_frames_chunk_size=0))
    flops = vggt_flops(model, frames, (size, size))
    return flops["aggregator"] + flops["depth"]


def storage_per_frame(size: int) -> tuple[float, float]:
    """Bytes per frame of a one-layer float16 VGGT-1B cache at `size`: the features alone, and with target and thumb."""
    config = VGGTConfig()
    grid = size // config.patch_size
    features = grid * grid * config.embed_dim * 2
    thumb = math.prod(default_thumb_size((size, size), config.patch_size)) * 3
    return features, features + grid * grid * 4 + thumb


def projection(quick: bool, device: torch.device, small: tuple[int, int]) -> Result:
    """The reference recipe: teacher hours per online run against one cache build, and the cache's storage."""
    at_recipe = device.type == "cuda" and not quick
    frames, size = (RECIPE_FRAMES, RECIPE_SIZE) if at_recipe else small
    measured = segment_seconds(frames, size, device, rounds=3 if quick else 5)
    recipe_flops = teacher_flops(RECIPE_FRAMES, RECIPE_SIZE)
    scale = 1.0 if at_recipe else recipe_flops / teacher_flops(*small)
    per_segment = measured * scale
    samples = RECIPE_STEPS * RECIPE_BATCH
    online_h = samples * per_segment / 3600
    features, total = storage_per_frame(RECIPE_SIZE)
    how = (f"measured at {frames}x{size}x{size}" if at_recipe else
           f"{measured:.2f} s measured at {frames}x{size}x{size}, x{scale:.0f} by FLOPs")
    assumed = samples * recipe_flops / ASSUMED_GPU_FLOPS / 3600
    return Result(
        f"8. projection, reference recipe (VGGT-1B, {RECIPE_STEPS} steps x {RECIPE_BATCH} segments x "
        f"{RECIPE_FRAMES}x{RECIPE_SIZE}x{RECIPE_SIZE}), teacher time of one online run on {device.type}",
        f"{per_segment:.2f} s/segment, {online_h:.1f} h/run",
        "storage 2.8 MB/frame/layer",
        abs(features / 1e6 - 2.8) < 0.05,
        f"{how} on {device.type}; {recipe_flops / 1e12:.0f} TFLOP per segment, {samples} teacher forwards per online "
        f"run, every run (on one GPU at an assumed {ASSUMED_GPU_FLOPS / 1e12:.0f} TFLOP/s, not measured: "
        f"{assumed:.1f} h/run); a cache pays one forward per distinct segment, once: D segments cost D/{samples} of "
        f"one online run's teacher time, and every cached run after reads them. Storage {features / 1e6:.2f} "
        f"MB/frame/layer of float16 features ({total / 1e6:.2f} MB with target and thumb), "
        f"{RECIPE_FRAMES * total / 1e6:.0f} MB/segment, {samples * RECIPE_FRAMES * total / 1e12:.1f} TB if each of "
        f"the {samples} samples were its own segment",
    )


def run(quick: bool, device: torch.device) -> list[Result]:
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-online-") as tmp:
        tiny = Setting("vggt-tiny-synthetic", "vggt-tiny-synthetic", 4, 4, 112, 12 if quick else 100, 2, {},
                       Path(tmp) / "tiny", device)
        generate_dataset(tiny.data, trajectories_per_env=2, frames=16, size=(96, 128), seed=0)
        rows.append(ablation(tiny, rounds=3 if quick else 5, warmup=1))
        big = Setting("VGGT-1B config, random weights", "vggt", RECIPE_LAYER, 2, 84, 3 if quick else 20, 1,
                      {"pretrained": False}, Path(tmp) / "vggt", device)
        generate_dataset(big.data, trajectories_per_env=1, frames=4, size=(96, 128), seed=0)
        rows.append(ablation(big, rounds=1 if quick else 3, warmup=0))
    rows.append(projection(quick, device, (big.frames, big.size)))
    return rows


if __name__ == "__main__":
    main(run, __doc__.splitlines()[0], sys.argv[1:])
