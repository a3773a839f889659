"""Figure 6: the ranking loss costs time linear in the number of sampled pairs K (no Python loops).

Times forward + backward of `ranking_loss` on one batch of segments for K = 2^12 .. 2^18 pairs per
segment, and K = 1 for the part that does not depend on K (sorting the targets). Reports the time
per pair and the slope of log(time - fixed) against log(K); linear means a slope of 1.
"""

from __future__ import annotations

import statistics
import sys

import numpy as np
import torch
from common import Result, interleaved, main

from come_distill.training.losses import ranking_loss

EXPONENTS = range(12, 19)
SLOPE_RANGE = (0.8, 1.2)


def run(quick: bool, device: torch.device) -> list[Result]:
    # A batch of segments as configs/vggt.yaml trains on: 8 x 32 frames of 37x37 patches (quick: 4 x 4 frames).
    batch, patches = (4, 4 * 37 * 37) if quick else (8, 32 * 37 * 37)
    gen = torch.Generator(device).manual_seed(0)
    scores = torch.randn(batch, patches, device=device, generator=gen, requires_grad=True)
    targets = torch.rand(batch, patches, device=device, generator=gen)

    def step(pairs: int) -> None:
        ranking_loss(scores, targets, num_pairs=pairs, generator=gen).backward()

    sizes = [1, *(2**e for e in EXPONENTS)]
    times = interleaved({str(k): lambda k=k: step(k) for k in sizes}, rounds=15 if quick else 20, device=device)
    median = {int(k): statistics.median(t) for k, t in times.items()}
    fixed = median[1]
    pairs = np.array(sizes[1:], dtype=float)
    above = np.array([median[k] - fixed for k in sizes[1:]])
    slope = float(np.polyfit(np.log(pairs), np.log(np.maximum(above, 1e-9)), 1)[0])
    raw_slope = float(np.polyfit(np.log(pairs), np.log([median[k] for k in sizes[1:]]), 1)[0])
    per_pair = [f"2^{e}: {above[i] / (batch * 2**e) * 1e9:.1f}" for i, e in enumerate(EXPONENTS)]
    return [
        Result(
            "6. ranking loss: slope of log(time - fixed) vs log(K)",
            f"{slope:.2f}",
            f"{SLOPE_RANGE[0]} .. {SLOPE_RANGE[1]}",
            SLOPE_RANGE[0] <= slope <= SLOPE_RANGE[1],
            f"fwd+bwd, {batch} segments x {patches} patches; fixed part (K=1) {fixed * 1e3:.1f} ms; "
            f"ns per pair {', '.join(per_pair)}; slope of log(time) itself {raw_slope:.2f}",
        )
    ]


if __name__ == "__main__":
    main(run, __doc__.splitlines()[0], sys.argv[1:])
