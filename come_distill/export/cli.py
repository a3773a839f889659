"""come-export: a trained predictor to the reference Co-Me format, safetensors, a Hugging Face Hub folder,
TorchScript or ONNX; the input is any checkpoint `come_distill.predictor.io.load_predictor` reads, or a shipped
predictor's name. Every format carries the predictor's record (teacher, its weights' sha256, layer, ...)."""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path

from come_distill.cache.targets import DEFAULT_TARGET, build_teacher
from come_distill.common.cli import CommandParser
from come_distill.common.configs import resolve_predictor
from come_distill.common.errors import run_command
from come_distill.common.paths import check_output
from come_distill.export.deploy import DEPLOY_NAMES, ONNX_OPSET, export_deployable
from come_distill.predictor.io import HUB_FILES, load_predictor, save_pretrained, save_safetensors
from come_distill.predictor.model import COME_FILES, ConfidencePredictor, check_finite
from come_distill.predictor.record import PredictorRecord, with_teacher

__all__ = ["FORMATS", "SAFETENSORS_NAME", "WRITES", "export", "main"]

SAFETENSORS_NAME = "predictor.safetensors"

FORMATS = {
    "come": "checkpoint.pth (bf16) + config.json, for the reference Co-Me runtime",
    "safetensors": f"{SAFETENSORS_NAME}, float32, the record in its metadata",
    "hub": "Hub folder: model.safetensors, config.json, model card README.md",
    "torchscript": f"{DEPLOY_NAMES['torchscript']}, traced, checked against eager",
    "onnx": f"{DEPLOY_NAMES['onnx']}, opset {ONNX_OPSET}, dynamic B, S, h, w, checked against eager "
            "(needs the onnx package: the [export] extra)",
}
"""Each format and what it writes into --out."""

WRITES = {"come": COME_FILES, "safetensors": (SAFETENSORS_NAME,), "hub": HUB_FILES,
          **{fmt: (name,) for fmt, name in DEPLOY_NAMES.items()}}
"""The names each format writes into --out (none of them may be an input)."""


def export(model: ConfidencePredictor, record: PredictorRecord, fmt: str, out: str | Path,
           iou_table: str | None = None) -> Path:
    """Write ``model`` into directory ``out`` as ``come`` (checkpoint.pth + config.json), ``safetensors``, ``hub``,
    ``torchscript`` or ``onnx``, each carrying ``record`` (the one written when the predictor was trained).

    Weights holding inf or NaN are refused: such a predictor only scores NaN.
    """
    check_finite(model.state_dict(), "the predictor to export")
    if fmt == "come":
        return model.to_come(out, **record.to_info())
    if fmt == "safetensors":
        return save_safetensors(model, Path(out) / SAFETENSORS_NAME, record)
    if fmt == "hub":
        return save_pretrained(model, out, record, iou_table)
    if fmt in DEPLOY_NAMES:
        return export_deployable(model, record, fmt, Path(out) / DEPLOY_NAMES[fmt])
    raise ValueError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")


def _main(argv: list[str]) -> int:
    """Parse the arguments, load, export."""
    formats = "\n".join(textwrap.fill(what, 79, initial_indent=f"  {name:<12} ", subsequent_indent=" " * 15)
                        for name, what in FORMATS.items())
    parser = CommandParser(prog="come-export", description=__doc__,
                           epilog=f"formats (--format), each written into --out:\n{formats}",
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="Lightning .ckpt, Co-Me directory or its checkpoint.pth, "
                        ".safetensors, Hub folder, or a shipped predictor's name (vggt-tiny-synthetic-l4, ...)")
    parser.add_argument("--format", choices=FORMATS, default="come", help="output format (default come; see below)")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--iou-table", type=Path, help="hub: a Markdown IoU table for the model card (results.md)")
    parser.add_argument("--teacher", help="the teacher preset the predictor was trained on (vggt, ...), recorded into "
                        "the export where the input records none (the released Co-Me checkpoints, older exports); "
                        "refused where it records another. The teacher is built to take its identity")
    parser.add_argument("--teacher-checkpoint", help="--teacher's weights: a file, a folder or a Hub id[@revision] "
                        "(default: the preset's)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = parser.parse_args(argv)
    if args.teacher_checkpoint and not args.teacher:
        parser.error("--teacher-checkpoint needs --teacher")
    checkpoint = resolve_predictor(args.checkpoint)
    inputs = {"checkpoint": checkpoint, "--iou-table": args.iou_table}
    check_output(args.out, "--out", inputs, shallow=inputs, nested=inputs, writes=WRITES[args.format])
    model, record = load_predictor(checkpoint)
    if args.teacher:
        teacher = build_teacher(args.teacher, args.teacher_checkpoint, [record.target or DEFAULT_TARGET])
        record = with_teacher(record, teacher, str(args.checkpoint))
    table = args.iou_table.read_text().strip() if args.iou_table else None
    print(export(model, record, args.format, args.out, table))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns 0 on success, 2 when the input cannot be exported or the arguments are bad
    (the exit status of every come-* command for an error it explains)."""
    return run_command("come-export", _main, argv)


if __name__ == "__main__":
    sys.exit(main())
