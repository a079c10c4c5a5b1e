"""The `ascore-train` command: prepare | train | export | evaluate | golden.

This module owns argument parsing and the error boundary: an `AscoreError` (bad input) is printed as one line
"ascore-train: error: ..." on stderr with exit status 2, never as a traceback.

Typical run (RedKitchen frames, a held-out block):
    ascore-train prepare --dataset ../shared/data/7scenes-redkitchen --frames 0-99,200-299 --cache cache
    ascore-train train --cache cache/240x320 --out runs/kitchen --preset cpu-small --iterations 20000
    ascore-train export --checkpoint runs/kitchen/checkpoint.pt --out models/kitchen.onnx
    ascore-train evaluate --model models/kitchen.onnx --dataset ../shared/data/7scenes-redkitchen \
        --frames 400-499 --json eval.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import AscoreError


def _add_dataset_args(parser: argparse.ArgumentParser, default_split: str | None) -> None:
    parser.add_argument("--dataset", required=True, help="dataset folder (7-Scenes, flat frames or DSAC*/ACE layout)")
    parser.add_argument("--split", default=default_split, choices=["train", "test", "all"], help="split to use")
    parser.add_argument("--frames", help="file with frame names, or comma-separated names, numbers, ranges A-B")
    parser.add_argument(
        "--poses-are-depth-camera",
        action="store_true",
        help="7-Scenes: read pose.txt as the depth camera's pose (colour pose = pose @ inv(colour_from_depth))",
    )


def _open(args):
    from .data import open_dataset, select_frames

    split = None if args.split == "all" else args.split
    dataset = open_dataset(args.dataset, split=split, poses_are_depth_camera=args.poses_are_depth_camera)
    return select_frames(dataset, args.frames)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ascore-train", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)

    prepare = commands.add_parser("prepare", help="compute and cache the per-cell ground truth")
    _add_dataset_args(prepare, "train")
    prepare.add_argument("--cache", required=True, help="cache root; files go to <cache>/<H>x<W>/")
    prepare.add_argument("--height", type=int, default=240)
    prepare.add_argument("--width", type=int, default=320)
    prepare.add_argument("--force", action="store_true", help="recompute frames that are already cached")

    train = commands.add_parser("train", help="train a model from a prepared cache")
    train.add_argument("--cache", required=True, help="a <cache>/<H>x<W> folder written by prepare")
    train.add_argument("--out", required=True, help="run folder: checkpoint.pt, train_log.jsonl")
    train.add_argument("--preset", default="cpu-small", help="lite | big (the paper's) | cpu-small (ours)")
    train.add_argument("--iterations", type=int, default=1000)
    train.add_argument("--batch-size", type=int, default=4)
    train.add_argument("--lr", type=float, default=1e-4)
    train.add_argument("--schedule", default="scaled", choices=["scaled", "paper"])
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    train.add_argument("--precision", default="auto", choices=["auto", "fp32"])
    train.add_argument("--no-augment", action="store_true")
    train.add_argument("--workers", type=int, default=1)
    train.add_argument("--threads", type=int, help="torch intra-op threads")
    train.add_argument("--checkpoint-every", type=int, default=200)
    train.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    train.add_argument("--stop-at", type=int, help="end this run at this iteration (continue later with --resume)")

    export = commands.add_parser("export", help="export a checkpoint to ONNX with the contract embedded")
    export.add_argument("--checkpoint", required=True)
    export.add_argument("--out", required=True, help="the .onnx file to write")
    export.add_argument("--height", type=int, help="input height (default: the training resolution)")
    export.add_argument("--width", type=int, help="input width (default: the training resolution)")
    export.add_argument("--accuracy", help="an evaluate JSON whose summary goes into the contract")

    evaluate = commands.add_parser("evaluate", help="localize held-out frames with ONNX Runtime + PoseLib")
    evaluate.add_argument("--model", required=True, help="an exported .onnx scene model")
    _add_dataset_args(evaluate, "test")
    evaluate.add_argument("--json", required=True, help="where to write per-frame errors and the summary")
    evaluate.add_argument("--threshold-px", type=float, default=10.0)
    evaluate.add_argument("--min-inliers", type=int, default=10)
    evaluate.add_argument("--threads", type=int)

    golden = commands.add_parser("golden", help="write the golden input and output tensors for the server's tests")
    golden.add_argument("--model", required=True, help="an exported .onnx scene model")
    golden.add_argument("--image", required=True, help="a real frame")
    golden.add_argument("--out", required=True, help="folder for <frame>.input.png and <frame>.golden.json")
    return parser


def _run(args) -> int:
    if args.command == "prepare":
        from .targets import prepare_cache

        dataset = _open(args)
        folder = prepare_cache(dataset, Path(args.cache), args.height, args.width, force=args.force)
        manifest = json.loads((folder / "manifest.json").read_text())
        print(f"{folder}: {len(manifest['frames'])} frames, {manifest['valid_cell_fraction']:.1%} cells valid")
        return 0
    if args.command == "train":
        from .train import TrainConfig, train

        config = TrainConfig(
            cache=args.cache,
            out_dir=args.out,
            preset=args.preset,
            iterations=args.iterations,
            batch_size=args.batch_size,
            lr=args.lr,
            schedule=args.schedule,
            seed=args.seed,
            device=args.device,
            precision=args.precision,
            augment=not args.no_augment,
            workers=args.workers,
            threads=args.threads,
            checkpoint_every=args.checkpoint_every,
            resume=args.resume,
            stop_at=args.stop_at,
        )
        summary = train(config)
        last = summary["losses_m"][-1] if summary["losses_m"] else None
        print(f"{summary['checkpoint']}: {summary['iterations']} iterations, last loss {last} m")
        return 0
    if args.command == "export":
        return _export(args)
    if args.command == "evaluate":
        from .evaluate import evaluate, write_report

        report = evaluate(
            args.model, _open(args), threshold_px=args.threshold_px, min_inliers=args.min_inliers, threads=args.threads
        )
        write_report(report, args.json)
        print(json.dumps(report["summary"], indent=2))
        return 0
    if args.command == "golden":
        from .golden import write_golden

        print(write_golden(args.model, args.image, args.out))
        return 0
    raise AssertionError(args.command)


def _export(args) -> int:
    from .export import check_parity, export_onnx, image_tensor
    from .targets import load_cache
    from .train import load_checkpoint, model_from_checkpoint

    payload = load_checkpoint(args.checkpoint)
    model = model_from_checkpoint(payload)
    height = args.height or payload["resolution"][0]
    width = args.width or payload["resolution"][1]
    accuracy = None
    if args.accuracy:
        try:
            accuracy = json.loads(Path(args.accuracy).read_text())["summary"]
        except (OSError, ValueError, KeyError) as error:
            raise AscoreError(f"{args.accuracy}: not an evaluate JSON ({error})") from None
    training = {
        **payload["training_data"],
        "iterations": payload["iteration"],
        "resolution": payload["resolution"],
        "last_loss_m": payload.get("last_loss_m"),
        "hardware": payload.get("hardware"),
        "config": {k: payload["config"][k] for k in ("batch_size", "lr", "schedule", "seed", "augment", "precision")},
    }
    contract = export_onnx(model, args.out, height, width, training=training, accuracy=accuracy)
    # Parity on a real training frame when the cache is still there and has the export size, else on zeros.
    import torch

    image_b1hw = torch.zeros(1, 1, height, width)
    try:
        _, samples = load_cache(Path(payload["config"]["cache"]))
        if samples and samples[0].image_hw.shape == (height, width):
            image_b1hw = image_tensor(samples[0].image_hw)
    except AscoreError:
        pass
    difference = check_parity(model, args.out, image_b1hw)
    print(f"{args.out}: {contract['architecture']['parameters']} parameters, ONNX Runtime parity {difference:.2e} m")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _run(args)
    except AscoreError as error:
        print(f"ascore-train: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
