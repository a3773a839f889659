"""Figure 4: the predictor's cost next to the teacher's, in FLOPs (VGGT-1B, 518x518) and in measured time.

FLOPs are counted with torch's FlopCounterMode on the meta device (no memory, no weights): VGGT-1B as
this project builds it (encoder + aggregator + depth and point heads; the camera head adds < 0.1 %,
see bench_teacher_path.py) against the predictor on its layer-15 features, for S = 1, 8, 32, 128 frames.
The time share is measured at a small size: vggt-tiny's full forward against the predictor's.
"""

from __future__ import annotations

import statistics
import sys

import torch
from common import Result, count_flops, interleaved, main, paired_ratio, vggt_flops

from come_distill.backbones import build
from come_distill.backbones.vggt import VGGT, VGGTConfig
from come_distill.predictor import ConfidencePredictor

FRAMES = (1, 8, 32, 128)
TARGET_SHARE = 0.01  # at S = 128


def predictor_flops(predictor: ConfidencePredictor, frames: int, grid: tuple[int, int]) -> int:
    features = torch.empty(1, frames, *grid, predictor.config["in_dim"], device="meta")
    return count_flops(lambda: predictor(features))


def run(quick: bool, device: torch.device) -> list[Result]:
    config = VGGTConfig(head_frames_chunk_size=0)  # chunking the heads' frames saves memory, not FLOPs
    size, grid = (config.img_size, config.img_size), (config.img_size // config.patch_size,) * 2
    with torch.device("meta"):
        vggt = VGGT(config)
        predictor = ConfidencePredictor(config.embed_dim)
    shares = {s: predictor_flops(predictor, s, grid) / sum(vggt_flops(vggt, s, size).values()) for s in FRAMES}

    frames, side = (4, 112) if quick else (8, 224)
    teacher = build("vggt-tiny").to(device)
    small = ConfidencePredictor(teacher.feature_dim).to(device).eval()
    images = torch.rand(1, frames, 3, side, side, device=device)
    features = teacher(images, layers=[4]).features[4]
    autocast = torch.autocast(device.type, torch.bfloat16, enabled=device.type == "cuda")  # as the teacher runs

    def predict() -> None:
        with torch.no_grad(), autocast:
            small(features)

    times = interleaved(
        {"teacher": lambda: teacher(images, layers=[4], targets=["depth", "point"]), "predictor": predict},
        rounds=9 if quick else 20,
        device=device,
    )
    time_share = paired_ratio(times["predictor"], times["teacher"])
    tiny_flops = predictor_flops(small.to("meta"), frames, (side // 14,) * 2) / sum(
        vggt_flops(teacher.model.to("meta"), frames, (side, side)).values()
    )
    listed = ", ".join(f"S={s}: {100 * share:.3f}%" for s, share in shares.items())
    return [
        Result(
            "4. predictor FLOPs / VGGT-1B forward FLOPs (518x518, S=128)",
            f"{100 * shares[128]:.3f}%",
            f"<= {100 * TARGET_SHARE:g}%",
            shares[128] <= TARGET_SHARE,
            f"{listed}; measured time share on vggt-tiny + predictor ({frames}x{side}x{side}): "
            f"{100 * time_share:.1f}% (FLOP share there {100 * tiny_flops:.1f}%; teacher "
            f"{statistics.median(times['teacher']) * 1e3:.0f} ms)",
        )
    ]


if __name__ == "__main__":
    main(run, __doc__.splitlines()[0], sys.argv[1:])
