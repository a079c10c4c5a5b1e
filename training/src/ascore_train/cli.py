"""The `ascore-train` command: prepare | train | export | evaluate | recover | golden | triangulate | map | annotate
| check.

This module owns argument parsing and the error boundary: an `AscoreError` (bad input) is printed as one line
"ascore-train: error: ..." on stderr with exit status 2, never as a traceback.

Typical run (RedKitchen frames, a held-out block):
    ascore-train prepare --dataset ../shared/data/7scenes-redkitchen --frames 0-99,200-299 --cache cache
    ascore-train train --cache cache/240x320 --out runs/kitchen --preset cpu-small --iterations 20000
    ascore-train export --checkpoint runs/kitchen/checkpoint.pt --out models/kitchen.onnx
    ascore-train evaluate --model models/kitchen.onnx --dataset ../shared/data/7scenes-redkitchen \
        --frames 400-499 --json eval.json

Sparse mode: `train --cache <cache>/sparse-<H>x<W>` (a triangulated cache) trains the sparse model (preset
cpu-small-sparse unless --preset); `export` writes a sparse checkpoint to the one sparse ONNX file; `evaluate`
localizes with a sparse file at the keypoints (threshold 12 * W / 640 px unless --threshold-px).

Lookup scenes (no training): `map --method lookup --dataset ... --frames ... --encoder alike-n.pth --out scene.onnx`
encodes the frames with a frozen ALIKE encoder and writes one dense scene file holding the map.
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
    train.add_argument(
        "--cache", required=True, help="a <cache>/<H>x<W> folder written by prepare, or a sparse-<H>x<W> one"
    )
    train.add_argument("--out", required=True, help="run folder: checkpoint.pt, train_log.jsonl")
    train.add_argument(
        "--preset",
        help="dense: lite | big (the paper's) | cpu-small (ours, default); "
        "sparse: sparse (the paper's) | cpu-small-sparse (ours, default)",
    )
    train.add_argument("--iterations", type=int, default=1000)
    train.add_argument(
        "--minutes",
        type=float,
        help="dense: train for this wall-clock budget instead of --iterations (the schedule runs over the fraction "
        "of the budget spent)",
    )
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
    train.add_argument(
        "--reprojection-from",
        type=int,
        help="dense: from this iteration on, train on the reprojection error with DSAC*'s validity rules (cells "
        "behind the camera, closer than 0.1 m, over 1000 px or over 0.1 m from their target keep the 3D loss); "
        "default: 3D loss throughout",
    )
    train.add_argument(
        "--augment-probability",
        type=float,
        default=0.5,
        help="dense: share of training samples that are warped, the rest are seen as queries are (default 0.5; "
        "1.0 = the reference recipe, which biases the coordinate maps, issue 21)",
    )
    train.add_argument(
        "--unwarped-tail",
        type=int,
        default=0,
        help="dense: the last N of --iterations see every sample unwarped, with a fresh optimiser and the learning "
        "rate restarted at --tail-lr (issue 21; default 0: none)",
    )
    train.add_argument("--tail-lr", type=float, default=3e-5, help="dense: learning rate of the tail (default 3e-5)")
    train.add_argument("--init-from", help="dense: start from this checkpoint's weights with a fresh optimiser")
    train.add_argument(
        "--no-bias-check", action="store_true", help="dense: skip the scale/bias check on the training frames"
    )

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
    evaluate.add_argument(
        "--threshold-px", type=float, help="PnP-RANSAC threshold (default: dense 10, sparse 12 * width / 640)"
    )
    evaluate.add_argument("--min-inliers", type=int, default=10)
    evaluate.add_argument("--threads", type=int)
    evaluate.add_argument(
        "--bias-check",
        action="store_true",
        help="dense: also fit a similarity of the depth targets onto the predictions per frame and overall, and the "
        "PnP position error in camera axes (run it on the mapping frames); warns when the scale is off by > 1 %%",
    )

    recover = commands.add_parser(
        "recover", help="dense: read a scene file's weights back into a checkpoint (to fine-tune it with --init-from)"
    )
    recover.add_argument("--model", required=True, help="a dense .onnx scene file written by ascore-train export")
    recover.add_argument("--out", required=True, help="the checkpoint to write (e.g. run/checkpoint.pt)")

    annotate = commands.add_parser(
        "annotate",
        help="write where the mapping frames were taken (mapping_cameras) into a scene file's contract, for the "
        "server's status page (map writes it itself)",
    )
    annotate.add_argument("--model", required=True, help="the .onnx scene file to annotate in place")
    _add_dataset_args(annotate, "train")

    golden = commands.add_parser("golden", help="write the golden input and output tensors for the server's tests")
    golden.add_argument("--model", required=True, help="an exported .onnx scene model")
    golden.add_argument("--image", required=True, help="a real frame")
    golden.add_argument("--out", required=True, help="folder for <frame>.input.png and <frame>.golden.json")

    triangulate = commands.add_parser(
        "triangulate", help="sparse ground truth: match Harris keypoints between posed RGB frames and triangulate"
    )
    _add_dataset_args(triangulate, "train")
    triangulate.add_argument("--cache", required=True, help="cache root; files go to <cache>/sparse-<H>x<W>/")
    triangulate.add_argument("--height", type=int, default=120)
    triangulate.add_argument("--width", type=int, default=160)
    triangulate.add_argument("--threshold", type=float, help="Harris response threshold (default: the detector's)")
    triangulate.add_argument("--max-keypoints", type=int, help="keypoints per frame (default 512)")
    triangulate.add_argument("--nms-radius", type=int, help="non-maximum suppression radius in pixels (default 3)")
    triangulate.add_argument("--border", type=int, help="no keypoints this close to the image edge (default 4)")
    triangulate.add_argument("--neighbours", type=int, help="nearest frames matched with each frame")
    triangulate.add_argument("--max-epipolar-px", type=float, help="epipolar distance limit of a match")
    triangulate.add_argument("--max-reprojection-px", type=float, help="reprojection error limit of a point")
    triangulate.add_argument("--min-angle-deg", type=float, help="smallest triangulation angle of a point")
    triangulate.add_argument(
        "--max-point-sigma-m", type=float, help="largest 1-sigma position uncertainty of a point (metres, 0: off)"
    )
    triangulate.add_argument(
        "--max-relative-sigma", type=float, help="largest 1-sigma position uncertainty of a point / its depth (0: off)"
    )
    triangulate.add_argument("--no-depth-check", action="store_true", help="ignore depth maps (RGB only)")

    check = commands.add_parser(
        "check",
        help="check that a capture folder maps: its layout, every frame's pose, intrinsics, image and depth, and "
        "the split into mapping and held-out frames (what the server runs on a capture upload)",
    )
    _add_dataset_args(check, "all")
    check.add_argument("--method", default="lookup", choices=["regression", "lookup"])
    check.add_argument("--holdout", default="auto", help="as map's --holdout")
    check.add_argument("--holdout-gap", type=int, default=20, help="as map's --holdout-gap")
    check.add_argument("--json", help="write the capture's summary here")

    from .settings import LookupSettings, RegressionSettings

    defaults = LookupSettings()
    regression = RegressionSettings()
    mapping = commands.add_parser(
        "map",
        help="map a scene from RGB-D frames with poses: regression on a frozen encoder (default) or lookup",
    )
    mapping.add_argument(
        "--method",
        default="regression",
        choices=["regression", "lookup"],
        help="regression: train A-SCoRe's head on the frozen encoder in --minutes; lookup: no training",
    )
    _add_dataset_args(mapping, None)
    mapping.add_argument("--encoder", required=True, help="an ALIKE state dict (.pth) with its LICENSE beside it")
    mapping.add_argument("--out", required=True, help="the .onnx scene file to write")
    mapping.add_argument("--height", type=int, default=defaults.height)
    mapping.add_argument("--width", type=int, default=defaults.width)
    mapping.add_argument("--threads", type=int, help="torch intra-op threads")
    group = mapping.add_argument_group("regression")
    group.add_argument(
        "--minutes", type=float, help=f"wall-clock budget of the mapping (default {regression.minutes:g})"
    )
    group.add_argument(
        "--iterations",
        type=int,
        help="train exactly this many steps instead of for --minutes: the same scene on any machine (one thread)",
    )
    mapping.add_argument(
        "--holdout",
        help="frames to evaluate on and not map: auto (the last fifth of five equal runs), none, or a frame spec "
        "(default: auto for regression, none for lookup)",
    )
    mapping.add_argument(
        "--holdout-gap", type=int, default=regression.holdout_gap, help="mapping frames this near one are dropped"
    )
    mapping.add_argument(
        "--min-accuracy",
        type=float,
        default=regression.min_pct_10cm_5deg,
        help="write the file only if this %% of held-out frames are within 10 cm / 5 deg",
    )
    mapping.add_argument("--json", help="write the held-out evaluation (per frame and summary) here")
    mapping.add_argument(
        "--progress-jsonl",
        help="append one JSON line per progress step here (stage, done, total; training: iteration, loss_m, eta_s): "
        "what the server's capture jobs follow",
    )
    group.add_argument("--head", default=regression.head, choices=["mlp", "attention"], help="the trained part")
    group.add_argument("--draws", type=int, default=regression.draws, help="bank entries per frame (1 unwarped)")
    group.add_argument("--batch-size", type=int, default=regression.batch_size)
    group.add_argument("--lr", type=float, default=regression.lr)
    group.add_argument("--seed", type=int, default=regression.seed)
    group.add_argument("--device", default=regression.device, choices=["auto", "cpu", "cuda"])
    group.add_argument("--accuracy", help="with --holdout none: an evaluate JSON of the same recipe to record")
    group = mapping.add_argument_group("lookup")
    group.add_argument(
        "--retrieve-frames", type=int, default=defaults.retrieve_frames, help="mapping frames searched per query"
    )
    group.add_argument(
        "--descriptor-dim", type=int, default=defaults.descriptor_dim, help="PCA dimensions of the map descriptors"
    )
    group.add_argument(
        "--cells-per-frame", type=int, default=defaults.cells_per_frame, help="map entries kept per frame"
    )
    group.add_argument("--temperature", type=float, default=defaults.temperature, help="softmax temperature")
    group.add_argument("--max-file-mb", type=float, default=defaults.max_file_mb, help="refuse larger maps")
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
        return _train(args)
    if args.command == "export":
        return _export(args)
    if args.command == "evaluate":
        from .evaluate import evaluate, write_report

        dataset = _open(args)
        report = evaluate(
            args.model, dataset, threshold_px=args.threshold_px, min_inliers=args.min_inliers, threads=args.threads
        )
        if args.bias_check:
            from .bias import format_bias
            from .evaluate import evaluate_bias

            report["bias_check"] = evaluate_bias(args.model, dataset, args.threshold_px or 10.0, args.threads)
        write_report(report, args.json)
        print(json.dumps(report["summary"], indent=2))
        if args.bias_check:
            print(format_bias(report["bias_check"]["summary"]))
        return 0
    if args.command == "recover":
        from .recover import checkpoint_from_onnx

        result = checkpoint_from_onnx(args.model, args.out)
        print(
            f"{result['checkpoint']}: {result['preset']} at iteration {result['iteration']}, ONNX Runtime parity "
            f"{result['max_difference_m']:.2e} m"
        )
        return 0
    if args.command == "annotate":
        from .contract import mapping_cameras, read_contract, write_contract

        dataset = _open(args)
        contract = read_contract(args.model)
        contract["mapping_cameras"] = mapping_cameras([f.world_from_camera for f in dataset.frames])
        write_contract(args.model, contract)
        print(f"{args.model}: {len(contract['mapping_cameras']['positions'])} mapping camera positions")
        return 0
    if args.command == "golden":
        from .golden import write_golden

        print(write_golden(args.model, args.image, args.out))
        return 0
    if args.command == "triangulate":
        return _triangulate(args)
    if args.command == "map":
        return _map(args)
    if args.command == "check":
        from .check import check_capture

        summary = check_capture(_open(args), args.method, args.holdout, args.holdout_gap)
        text = json.dumps(summary, indent=2)
        if args.json:
            Path(args.json).write_text(text + "\n")
        print(text)
        return 0
    raise AssertionError(args.command)


def _map(args) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.method == "lookup":
        if args.split is None:
            args.split = "train"  # the lookup's default since issue 22
        return _map_lookup(args)
    return _map_regression(args)


def _map_regression(args) -> int:
    from tqdm import tqdm

    from .frozen.mapping import RegressionSettings, map_regression_scene
    from .progress import ProgressLog

    if args.minutes is not None and args.iterations is not None:
        raise AscoreError("--minutes and --iterations are two ways to say how long to train: give one")
    settings = RegressionSettings(
        height=args.height,
        width=args.width,
        head=args.head,
        minutes=RegressionSettings.minutes if args.minutes is None else args.minutes,
        iterations=args.iterations,
        draws=args.draws,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        holdout=args.holdout or "auto",
        holdout_gap=args.holdout_gap,
        min_pct_10cm_5deg=args.min_accuracy,
        device=args.device,
    )
    if args.accuracy and settings.holdout != "none":
        raise AscoreError("--accuracy records a development run's accuracy; it goes with --holdout none")
    accuracy = None
    if args.accuracy:
        accuracy = {**_read_accuracy(args), "source": f"development run ({Path(args.accuracy).name})"}
    tty = sys.stderr.isatty()
    state = {"next_line": 0.1, "shown": 0, "bar": None, "frames_bar": None}

    log = ProgressLog(args.progress_jsonl)

    def frames_progress(done: int, total: int) -> None:
        log.write("encode", done, total)
        if tty:
            if state["frames_bar"] is None:
                state["frames_bar"] = tqdm(total=total, desc="encode", unit="frame")
            state["frames_bar"].update(done - state["frames_bar"].n)
            if done == total:
                state["frames_bar"].close()
        elif done == total or done % max(1, total // 10) == 0:
            print(f"map: encoded {done}/{total} frames", file=sys.stderr, flush=True)

    unit = "it" if args.iterations is not None else "s"

    def train_progress(done: float, total: float, iteration: int, loss_m: float, lr: float) -> None:
        """A bar over the training's seconds or steps on a terminal (tqdm's ETA), else a line every tenth."""
        eta_s = max(total - done, 0.0) if unit == "s" else None
        log.write("train", round(done, 1), round(total, 1), iteration=iteration, loss_m=loss_m, eta_s=eta_s)
        if tty:
            if state["bar"] is None:
                state["bar"] = tqdm(total=round(total), desc="train", unit=unit)
            bar = state["bar"]
            step = round(done) - state["shown"]
            if step > 0:
                bar.update(step)
                state["shown"] += step
            bar.set_postfix(it=iteration, loss=f"{loss_m:.3f}m", lr=f"{lr:.1e}", refresh=False)
        elif done >= state["next_line"] * total:
            state["next_line"] += 0.1
            eta = f", ETA {max(total - done, 0.0):.0f} s" if unit == "s" else ""
            print(
                f"map: train {done:.0f}/{total:.0f} {unit}, {iteration} it, loss {loss_m:.3f} m, lr {lr:.1e}{eta}",
                file=sys.stderr,
                flush=True,
            )

    dataset = _open(args)
    try:
        contract, report = map_regression_scene(
            dataset, args.encoder, args.out, settings, accuracy, frames_progress, train_progress
        )
    finally:
        if state["bar"] is not None:
            state["bar"].close()
    if report is not None and args.json:
        from .evaluate import write_report

        write_report(report, args.json)
    trained = contract["training"]
    size_mb = Path(args.out).stat().st_size / 1e6
    print(
        f"{args.out}: {trained['frames']} frames x {trained['draws']} draws, {trained['iterations']} iterations in "
        f"{trained['mapping_seconds']} s, {size_mb:.1f} MB"
    )
    _print_accuracy(contract["accuracy"])
    return 0


def _print_accuracy(accuracy: dict | None) -> None:
    if accuracy is None:
        print("held out: none (--holdout none without --accuracy): the accuracy of this scene is not known")
        return
    median = accuracy.get("median_translation_cm")
    rotation = accuracy.get("median_rotation_deg")
    median_text = "not localized" if median is None else f"{median:.1f} cm / {rotation:.2f} deg"
    print(
        f"held out ({accuracy['frames']} frames, {accuracy['source']}): median {median_text}, "
        f"{accuracy['pct_5cm_5deg']:.1f} % within 5 cm / 5 deg, "
        f"{accuracy['pct_10cm_5deg']:.1f} % within 10 cm / 5 deg"
    )


def _map_lookup(args) -> int:
    from .lookup.export import LookupSettings, map_lookup_scene
    from .progress import ProgressLog
    from .progress import progress as show_progress

    settings = LookupSettings(
        height=args.height,
        width=args.width,
        retrieve_frames=args.retrieve_frames,
        descriptor_dim=args.descriptor_dim,
        cells_per_frame=args.cells_per_frame,
        temperature=args.temperature,
        max_file_mb=args.max_file_mb,
        holdout=args.holdout or LookupSettings.holdout,
        holdout_gap=args.holdout_gap,
        min_pct_10cm_5deg=args.min_accuracy,
    )
    dataset = _open(args)
    log = ProgressLog(args.progress_jsonl)
    contract, report = map_lookup_scene(
        dataset,
        args.encoder,
        args.out,
        settings,
        progress=lambda frames: log.frames(show_progress(frames, "map"), "encode"),
    )
    if report is not None and args.json:
        from .evaluate import write_report

        write_report(report, args.json)
    size_mb = Path(args.out).stat().st_size / 1e6
    mapped = contract["map"]
    print(
        f"{args.out}: {mapped['frames']} frames ({len(mapped['frames_skipped'])} skipped without depth), "
        f"{mapped['valid_cells']} map cells, {size_mb:.1f} MB, mapped in {contract['training']['mapping_seconds']} s"
    )
    _print_accuracy(contract["accuracy"])
    return 0


def _triangulate(args) -> int:
    from dataclasses import replace

    from .data import open_dataset, select_frames
    from .detector import DetectorConfig
    from .triangulate import MatchConfig, prepare_sparse_cache

    split = None if args.split == "all" else args.split
    dataset = open_dataset(
        args.dataset, split=split, poses_are_depth_camera=args.poses_are_depth_camera, rgb_only=args.no_depth_check
    )
    dataset = select_frames(dataset, args.frames)
    detector = {"threshold": args.threshold, "max_keypoints": args.max_keypoints}
    detector |= {"nms_radius_px": args.nms_radius, "border_px": args.border}
    matching = {"neighbours": args.neighbours, "max_epipolar_px": args.max_epipolar_px}
    matching |= {"max_reprojection_px": args.max_reprojection_px, "min_angle_deg": args.min_angle_deg}
    matching |= {"max_point_sigma_m": args.max_point_sigma_m, "max_relative_sigma": args.max_relative_sigma}
    try:
        detector_config = replace(DetectorConfig(), **{k: v for k, v in detector.items() if v is not None})
        match_config = replace(MatchConfig(), **{k: v for k, v in matching.items() if v is not None})
    except ValueError as error:
        raise AscoreError(f"triangulate: {error}") from None
    report = prepare_sparse_cache(dataset, Path(args.cache), args.height, args.width, detector_config, match_config)
    print(json.dumps(report, indent=2))
    return 0


def _export(args) -> int:
    from .export import check_parity, export_onnx, image_tensor
    from .targets import load_cache
    from .train import load_checkpoint, model_from_checkpoint, training_summary

    payload = load_checkpoint(args.checkpoint)
    if payload.get("mode") == "sparse":
        return _export_sparse(args, payload)
    model = model_from_checkpoint(payload)
    height = args.height or payload["resolution"][0]
    width = args.width or payload["resolution"][1]
    accuracy = _read_accuracy(args)
    contract = export_onnx(model, args.out, height, width, training=training_summary(payload), accuracy=accuracy)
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


def _is_sparse_cache(folder: str) -> bool:
    try:
        return json.loads((Path(folder) / "manifest.json").read_text()).get("kind") == "sparse"
    except (OSError, ValueError, AttributeError):
        return False  # the dense path reports a missing or bad manifest


def _train(args) -> int:
    """Dense or sparse training, chosen by the cache's manifest; the two configs take the same options."""
    sparse = _is_sparse_cache(args.cache)
    if sparse:
        from .train_sparse import SparseTrainConfig as Config
        from .train_sparse import train_sparse as run
    else:
        from .train import TrainConfig as Config
        from .train import train as run

    config = Config(
        cache=args.cache,
        out_dir=args.out,
        preset=args.preset or ("cpu-small-sparse" if sparse else "cpu-small"),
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
        **(
            {}
            if sparse
            else {
                "reprojection_from": args.reprojection_from,
                "init_from": args.init_from,
                "augment_probability": args.augment_probability,
                "unwarped_tail": args.unwarped_tail,
                "minutes": args.minutes,
                "tail_lr": args.tail_lr,
                "bias_check": not args.no_bias_check,
            }
        ),
    )
    summary = run(config)
    last = summary["losses_m"][-1] if summary["losses_m"] else None
    mode = "sparse, " if sparse else ""
    print(f"{summary['checkpoint']}: {mode}{summary['iterations']} iterations, last loss {last} m")
    if summary.get("bias_check"):
        from .bias import format_bias

        print(format_bias(summary["bias_check"]["summary"]))
    return 0


def _read_accuracy(args) -> dict | None:
    """The summary of the `evaluate` JSON named by --accuracy, for the contract."""
    if not args.accuracy:
        return None
    try:
        return json.loads(Path(args.accuracy).read_text())["summary"]
    except (OSError, ValueError, KeyError) as error:
        raise AscoreError(f"{args.accuracy}: not an evaluate JSON ({error})") from None


def _export_sparse(args, payload: dict) -> int:
    from .sparse import export_sparse_checkpoint

    accuracy = _read_accuracy(args)
    contract, differences = export_sparse_checkpoint(payload, args.out, args.height, args.width, accuracy)
    parity = ", ".join(f"{name} {value:.2e}" for name, value in differences.items())
    print(f"{args.out}: sparse, {contract['architecture']['parameters']} parameters, ONNX Runtime parity {parity}")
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
