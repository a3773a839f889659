"""`come-masks`: a trained predictor's (and the teacher's) merge masks over a folder of your own frames.

The frames (sorted by name) are cut into segments of `--segment-length`; each frame is scaled to cover the input
size (`--image-size`, else the predictor's training size, else the teacher's) keeping its aspect ratio and
centre-cropped, as come-cache does, and the command says which size it used. The teacher runs on each segment for
the predictor's layer and its confidence, the predictor scores the features, and both merge masks come from
`merge.rule.merge_mask` over the whole segment, as the metric computes them. One PNG per frame: the frame, the
predictor's and the teacher's masks at each ratio (`--no-teacher` leaves the teacher's out) and the teacher's
confidence map. masks.csv has a row per frame: the IoU of the two masks on that frame (`iou_p50` for p = 0.5, as
every metric is named) and on its whole segment (`segment_iou_p50`, the metric's). `--out` is never the frames'
folder (nor the predictor or teacher).
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib import colormaps
from PIL import Image
from rich.progress import Progress

from come_distill.cache.targets import (
    CONFIDENCE,
    DEFAULT_TARGET,
    TARGETS,
    TargetSettings,
    build_teacher,
    compute_targets,
)
from come_distill.common import cli
from come_distill.common.devices import resolve_device
from come_distill.common.errors import UsageError, run_command
from come_distill.common.paths import check_output, distinct
from come_distill.evaluation.metrics import iou_key
from come_distill.evaluation.pictures import labelled_panels, overlay_mask
from come_distill.merge.rule import activate, expand_mask_to_patches, iou, merge_mask
from come_distill.predictor.io import load_predictor
from come_distill.predictor.record import check_teacher
from come_distill.sources.datasets import IMAGE_SUFFIXES
from come_distill.sources.images import load_rgb, preprocess

__all__ = ["MasksSettings", "SegmentMasks", "main", "picture_names", "render_segment"]


@dataclass
class MasksSettings:
    """Everything `come-masks` is asked to do: one field per flag (`common.cli`)."""

    model: str = cli.flag_field("teacher preset (vggt, pi3, ...; come-cache --model)")
    predictor: Path = cli.flag_field("trained predictor: Lightning .ckpt, Co-Me folder, .safetensors or "
                                     "save_pretrained folder", type=Path)
    images: Path = cli.flag_field("folder of frames (png/jpg), in name order", type=Path)
    out: Path = cli.flag_field("output folder (one PNG per frame, masks.csv)", type=Path)
    checkpoint: str | None = cli.flag_field(
        "teacher weights: a file, a folder or a Hub id[@revision] (default: preset's)", default=None)
    ratios: tuple[float, ...] = cli.ratios(
        (0.5,), "merge ratios p, each in [0, 1] (default 0.5): a predictor and a teacher panel each",
        legacy=(cli.renamed("--p", "--ratios"),))
    group: tuple[int, int] = cli.group()
    segment_length: int | None = cli.flag_field(
        "frames per segment (default: the predictor's, else 8)", default=None, type=cli.count(1))
    image_size: tuple[int, int] | None = cli.image_size(
        "teacher input HxW (default: the predictor's training size, else the teacher's); each frame is scaled to "
        "cover it and centre-cropped", legacy=True)
    no_teacher: bool = cli.flag_field(
        "leave the teacher's merge mask out of the pictures", default=False, action="store_true")
    device: str = cli.device()


def _frames(folder: Path) -> list[Path]:
    """The image files of `folder`, sorted by name."""
    if not folder.is_dir():
        raise UsageError(f"--images {folder} is not a folder; pass the folder that holds your frames")
    frames = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not frames:
        raise UsageError(f"--images {folder} holds no {'/'.join(sorted(IMAGE_SUFFIXES))} files")
    return frames


def picture_names(frames: Sequence[Path]) -> list[str]:
    """The picture file of each frame: `<stem>.png`, and `<name>.png` for frames that share a stem (`a.png`, `a.jpg`).

    Each picture is one frame's, named after it: the plain stem where it is unique (what a folder of frames
    usually gives), the whole file name where two frames differ only by extension, since dropping either
    would lose a picture and refusing would turn away a valid folder. Names that still meet are refused.
    """
    stems = Counter(f.stem.casefold() for f in frames)
    names = [f"{f.stem}.png" if stems[f.stem.casefold()] == 1 else f"{f.name}.png" for f in frames]
    distinct(names, "pictures")
    return names


def confidence_map(conf: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
    """uint8 RGB [S, H, W, 3] of per-patch confidence [S, h, w]: viridis of its rank in the segment (bright = high)."""
    ranks = conf.flatten().argsort().argsort().float() / max(1, conf.numel() - 1)
    rgb = colormaps["viridis"](ranks.reshape(conf.shape).numpy())[..., :3]
    patches = torch.from_numpy((rgb * 255).astype(np.uint8)).permute(0, 3, 1, 2)
    return torch.nn.functional.interpolate(patches, size=size, mode="nearest").permute(0, 2, 3, 1).numpy()


@dataclass
class SegmentMasks:
    """One segment drawn: a picture per frame (uint8 HWC) and, per ratio, the IoU of the two masks on each frame's
    groups and on the whole segment's."""

    pictures: list[np.ndarray]
    frame_iou: dict[float, list[float]]
    segment_iou: dict[float, float]


def render_segment(frames: np.ndarray, conf: torch.Tensor, scores: torch.Tensor, ratios: Sequence[float],
                   group: tuple[int, int], teacher_mask: bool, label: str = "teacher confidence") -> SegmentMasks:
    """Per-frame panels and IoUs of the two masks at each ratio.

    `frames` uint8 [S, H, W, 3] as the teacher saw them, `conf` the teacher's pooled confidence (or the merge cost
    the predictor learned: `label` names it) and `scores` the predictor's activated scores, [S, h, w] each. The masks are the segment's (one quantile over all its groups,
    as the metric's); a frame's IoU compares them on that frame's groups (1 where neither merges any).
    """
    grid = tuple(conf.shape[-2:])
    shown = ["predictor", "teacher"] if teacher_mask else ["predictor"]
    panels: list[list[tuple[str, np.ndarray]]] = [[("frame", frame)] for frame in frames]
    frame_iou, segment_iou = {}, {}
    for p in ratios:
        masks = {name: merge_mask(x[None].float(), p, group) for name, x in (("predictor", scores), ("teacher", conf))}
        segment_iou[p] = float(iou(masks["predictor"], masks["teacher"])[0])
        frame_iou[p] = iou(masks["predictor"][0], masks["teacher"][0]).tolist()
        patch = {k: expand_mask_to_patches(m, grid, group)[0] for k, m in masks.items()}
        for i, frame in enumerate(frames):
            panels[i] += [(f"{k} p={p:g}", overlay_mask(frame[None], patch[k][i : i + 1])[0]) for k in shown]
    confidence = confidence_map(conf, frames.shape[1:3])
    pictures = [labelled_panels([*frame_panels, (label, confidence[i])])
                for i, frame_panels in enumerate(panels)]
    return SegmentMasks(pictures, frame_iou, segment_iou)


def _parser() -> argparse.ArgumentParser:
    """come-masks' flags, one per `MasksSettings` field, and --debug."""
    return cli.command_parser("come-masks", __doc__, MasksSettings)


def _size_note(sources: Counter, size: tuple[int, int], origin: str) -> str:
    """What the frames became: `5 frames of 250x333 -> 224x224 (HxW, ...)`."""
    shapes = ", ".join(f"{n} of {cli.format_image_size(shape)}" for shape, n in sources.items())
    return (f"frames ({shapes}, HxW) scaled to cover {cli.format_image_size(size)} ({origin}) keeping their aspect "
            "ratio and centre-cropped, as come-cache does; --image-size HxW for another size")


def _main(argv: list[str]) -> int:
    """Parse, load the teacher and the predictor, render every segment of the folder."""
    settings = cli.settings_from(MasksSettings, _parser().parse_args(cli.upgrade_argv(argv, MasksSettings)))
    inputs = {"--images": settings.images, "--predictor": settings.predictor, "--checkpoint": settings.checkpoint}
    # The pictures and masks.csv go to the top of --out, nothing is removed and the frames are listed at the top
    # of --images: only an --out that is one of the inputs mixes with them.
    check_output(settings.out, "--out", inputs, shallow=inputs, nested=inputs)
    frames = _frames(settings.images)
    names = picture_names(frames)
    predictor, record = load_predictor(settings.predictor)
    if record.layer is None:
        raise UsageError(f"{settings.predictor} does not record its layer; export it from the Lightning checkpoint")
    target = record.target or DEFAULT_TARGET  # the teacher's masks are those of the target the predictor learned
    if target not in TARGETS:
        raise UsageError(f"{settings.predictor} learned the target {target!r}, which this come-distill does not know "
                         f"(targets: {', '.join(TARGETS)})")
    label = "teacher confidence" if TARGETS[target].kind == CONFIDENCE else f"teacher {target}"
    device = resolve_device(settings.device)
    teacher = build_teacher(settings.model, settings.checkpoint, [target]).to(device)
    if teacher.feature_dim != predictor.config["in_dim"]:
        raise UsageError(f"the predictor reads {predictor.config['in_dim']}-dim features, {settings.model} has "
                         f"{teacher.feature_dim}: pass the teacher it was trained on ({record.provenance.teacher})")
    check_teacher(record, teacher, str(settings.predictor))
    size, origin = next((tuple(s), origin) for s, origin in ((settings.image_size, "--image-size"),
                                                             (record.image_size, "the predictor's training size"),
                                                             (teacher.default_image_size, "the teacher's size")) if s)
    length = settings.segment_length or record.segment_length or 8
    predictor = predictor.to(device).eval()
    settings.out.mkdir(parents=True, exist_ok=True)
    rows, sources = [], Counter()
    with Progress() as progress, torch.no_grad():
        task = progress.add_task("come-masks", total=len(frames))
        for start in range(0, len(frames), length):
            chunk, chunk_names = frames[start : start + length], names[start : start + length]
            decoded = [load_rgb(f) for f in chunk]
            sources.update(frame.shape[:2] for frame in decoded)
            images = torch.stack([preprocess(frame, size, teacher.patch_size) for frame in decoded])
            features, targets = compute_targets(teacher, images[None].to(device), [record.layer], [target],
                                                TargetSettings(record.layer, settings.group))
            conf = targets[target][0].cpu()
            scores = activate(predictor(features[record.layer])[0]).cpu()
            shown = (images.permute(0, 2, 3, 1) * 255).round().to(torch.uint8).numpy()
            drawn = render_segment(shown, conf, scores, settings.ratios, settings.group, not settings.no_teacher,
                                   label)
            for i, (path, name, picture) in enumerate(zip(chunk, chunk_names, drawn.pictures)):
                Image.fromarray(picture).save(settings.out / name)
                row = {"frame": path.name, "picture": name, "segment": start // length}
                row |= {iou_key(p): f"{drawn.frame_iou[p][i]:.4f}" for p in settings.ratios}
                row |= {f"segment_{iou_key(p)}": f"{drawn.segment_iou[p]:.4f}" for p in settings.ratios}
                rows.append(row)
            progress.advance(task, len(chunk))
    with (settings.out / "masks.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(_size_note(sources, size, origin))
    print(f"{len(rows)} frames in {rows[-1]['segment'] + 1} segments -> {settings.out}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `come-masks`; bad input ends with a message and exit code 2."""
    return run_command("come-masks", _main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
