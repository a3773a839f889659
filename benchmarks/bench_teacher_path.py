"""Figure 2: the cache builder's teacher runs less than the full model.

`come-cache --target depth` builds the teacher with the depth head only (`build(name, targets=["depth"])`:
encoder, aggregator, depth head) and never the camera or track heads. Measured: its forward against
a forward with every head this project implements (depth + point), same weights and images.

This project builds no camera or track head, so what the released VGGT-1B would add on top is
estimated in FLOPs from its published architecture, on the meta device: the camera head as 4
refinement iterations of a 4-block trunk (dim 2048, 16 heads, MLP ratio 4) over one camera token per
frame plus its adaLN modulation; the track head's feature extractor as a DPT head with 128
features (an upper bound: the released one stops at half resolution). The tracker itself works on
query points, whose number is the user's, and is not counted.
"""

from __future__ import annotations

import statistics
import sys

import torch
from common import Result, count_flops, interleaved, main, paired_ratio, vggt_flops
from torch import nn

from come_distill.backbones import build
from come_distill.backbones.dpt import DPTHead
from come_distill.common.layers import Block
from come_distill.backbones.vggt import VGGT, VGGTConfig

CAMERA_ITERATIONS, CAMERA_TRUNK_DEPTH, CAMERA_HEADS = 4, 4, 16
TRACK_FEATURES = 128


def camera_head_flops(config: VGGTConfig, frames: int) -> int:
    """The released camera head, estimated: its trunk and modulation over one 2C token per frame, 4 times."""
    dim = 2 * config.embed_dim
    with torch.device("meta"):
        trunk = nn.Sequential(*(Block(dim, CAMERA_HEADS, 4.0) for _ in range(CAMERA_TRUNK_DEPTH)))
        modulation = nn.Linear(dim, 3 * dim)
        tokens = torch.empty(1, frames, dim)
    return CAMERA_ITERATIONS * count_flops(lambda: modulation(trunk(tokens)))


def track_features_flops(config: VGGTConfig, frames: int, tokens: dict[int, torch.Tensor]) -> int:
    """The released track head's DPT feature extractor, estimated from above by this project's DPT head."""
    with torch.device("meta"):
        head = DPTHead(
            2 * config.embed_dim,
            config.patch_size,
            output_dim=TRACK_FEATURES,
            features=TRACK_FEATURES,
            out_channels=config.head_out_channels,
            intermediate_layer_idx=config.head_intermediate_layers,
            frames_chunk_size=0,
        )
    size = (config.img_size, config.img_size)
    return count_flops(lambda: head(tokens, size))


def released_flops(frames: int) -> tuple[dict[str, int], int, int]:
    """VGGT-1B at 518x518: FLOPs of the parts this project builds, and estimates of the camera and track heads."""
    config = VGGTConfig(head_frames_chunk_size=0)  # chunking saves memory, not FLOPs
    with torch.device("meta"):
        model = VGGT(config)
    built = vggt_flops(model, frames, (config.img_size, config.img_size))
    grid = config.img_size // config.patch_size
    tokens = {
        i: torch.empty(1, frames, grid * grid, 2 * config.embed_dim, device="meta")
        for i in config.head_intermediate_layers
    }
    return built, camera_head_flops(config, frames), track_features_flops(config, frames, tokens)


def run(quick: bool, device: torch.device) -> list[Result]:
    name, frames, side, layer = ("vggt-tiny", 4, 224, 4) if quick else ("vggt", 32, 518, 15)
    cache_teacher = build(name, targets=["depth"], pretrained=False).to(device)
    full_teacher = build(name, pretrained=False).to(device)
    images = torch.rand(1, frames, 3, side, side, device=device)
    times = interleaved(
        {
            "cache": lambda: cache_teacher(images, layers=[layer], targets=["depth"]),
            "full": lambda: full_teacher(images, layers=[layer], targets=["depth", "point"]),
        },
        rounds=7 if quick else 10,
        device=device,
    )
    ratio = paired_ratio(times["cache"], times["full"])

    built, camera, track = released_flops(frames)
    cache_flops = built["aggregator"] + built["depth"]
    released = sum(built.values()) + camera + track
    return [
        Result(
            f"2. teacher path: depth-only / depth+point forward time ({name}, {frames}x{side}x{side})",
            f"{ratio:.3f}",
            "< 1.0",
            ratio < 1.0,
            f"saving {100 * (1 - ratio):.1f}% of the time ({statistics.median(times['full']) * 1e3:.0f} ms full); "
            f"VGGT-1B FLOPs at {frames}x518x518: cache path {cache_flops / 1e12:.1f} T, point head "
            f"{built['point'] / 1e12:.2f} T, camera head ~{camera / 1e12:.3f} T, track features <= {track / 1e12:.2f} T "
            f"(tracker not counted): cache path / released model = {cache_flops / released:.3f}",
        )
    ]


if __name__ == "__main__":
    main(run, __doc__.splitlines()[0], sys.argv[1:])
