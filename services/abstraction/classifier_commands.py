"""`gspl abstraction train`, `eval` and `compare`: train a classifier on a data folder,
score it, and score several on the pairs none of them trained on; each returns its report
and the lines to print."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from common.progress_bar import STDERR, progress_bar
from services.abstraction.classifier import load_classifier, save_classifier
from services.abstraction.command_error import CommandError
from services.abstraction.compare import Entrant, compare_classifiers
from services.abstraction.dataset import DataError, load_pairs
from services.abstraction.evaluate import NEAR_MM, evaluate_classifier, write_report
from services.abstraction.torch_setup import command_device
from services.abstraction.train import (
    EpochRecord,
    TrainOptions,
    checkpoint_meta,
    train_classifier,
    trainable_split,
)


def train(
    data: Path,
    out: Path,
    late_fusion: bool | None,
    device: str,
    threads: int,
    **settings: Any,
) -> dict[str, Any]:
    """Train with ``TrainOptions(**settings)`` on ``data`` under a progress bar and write
    the checkpoint ``out``; the run's summary. ``late_fusion`` None picks late fusion for
    cross-view data. CommandError for bad settings, bad data or options the data cannot
    meet."""
    dev = command_device(device, threads)
    try:
        options = TrainOptions(**settings, late_fusion=bool(late_fusion))
        pairs, manifest, graph = load_pairs(data)
    except (DataError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    if late_fusion is None:  # late fusion is what was shown to use the cross view
        options = replace(options, late_fusion=pairs.views == 2)
    try:
        train_pairs = int(trainable_split(pairs, options)[0].sum())
    except ValueError as exc:
        raise CommandError(f"{data}: {exc}") from None
    epochs, batches = options.epochs, -(-train_pairs // options.batch_size)
    start = time.perf_counter()
    with progress_bar("train") as progress:
        task = progress.add_task("train", total=epochs * batches, info="")
        last: dict[str, str] = {"epoch": ""}

        def on_batch(epoch: int, done: int, loss: float) -> None:
            info = f"epoch {epoch}/{epochs}  loss {loss:.3f}  {last['epoch']}"
            progress.update(task, completed=(epoch - 1) * batches + done, info=info)

        def on_epoch(r: EpochRecord) -> None:
            held = "-" if r.held_out_accuracy is None else f"{r.held_out_accuracy:.2%}"
            last["epoch"] = f"(epoch {r.epoch}: train {r.train_accuracy:.2%}, held-out {held})"
            STDERR.print(f"epoch {r.epoch}: loss {r.loss:.4f}  {last['epoch']}  {r.seconds:.0f} s")

        model, history = train_classifier(pairs, graph, options, dev, on_batch, on_epoch)
    save_classifier(out, model, checkpoint_meta(manifest, options, history))
    final = history[-1]
    return {
        "checkpoint": str(out),
        "pairs": len(pairs),
        "train_pairs": train_pairs,
        "options": asdict(options),
        "held_out_accuracy": final.held_out_accuracy,
        "train_accuracy": final.train_accuracy,
        "seconds": round(time.perf_counter() - start, 1),
    }


def percent(rate: float | None) -> str:
    """A rate as a percentage, or n/a for a rate over no pairs."""
    return "n/a" if rate is None else f"{rate:.2%}"


def evaluate(
    data: Path,
    ckpt: Path,
    noise: bool,
    out: Path | None,
    seed: int,
    device: str,
    threads: int,
) -> tuple[dict[str, Any], list[str]]:
    """Score ``ckpt`` on ``data`` and write STEM.json and STEM.png (STEM: ``out``, else
    beside the checkpoint); the report and its summary lines. CommandError for data or a
    checkpoint that cannot be scored."""
    dev = command_device(device, threads)
    try:
        pairs, manifest, graph = load_pairs(data)
        model, meta = load_classifier(ckpt, dev, len(graph))
        report = evaluate_classifier(model, graph, pairs, manifest, meta, dev, noise, seed)
    except (DataError, ValueError, FileNotFoundError) as exc:
        raise CommandError(str(exc)) from None
    report = {"checkpoint": str(ckpt), "data": str(data), **report}
    stem = out or ckpt.with_name(ckpt.stem + ("-eval-noise" if noise else "-eval"))
    if stem.suffix in (".json", ".png"):
        stem = stem.with_suffix("")
    json_path, png_path = (stem.with_name(stem.name + ext) for ext in (".json", ".png"))
    write_report(report, json_path, png_path)
    return report, [*evaluation_lines(report), f"wrote {json_path} and {png_path}"]


def evaluation_lines(report: dict[str, Any]) -> list[str]:
    """The summary of an evaluation report: accuracy overall, by flag, height, margin and
    nearest rule, and the top confusions."""
    lines = [
        f"{report['split']} pairs {report['pairs']},"
        f" {'noisy' if report['noise'] else 'clean'} images:"
        f" accuracy {report['accuracy']:.2%} (structure {report['structure_accuracy']:.2%},"
        f" flag {report['flag_accuracy']:.2%})"
    ]
    for state in ("unflagged", "flagged"):
        r = report[state]
        lines.append(f"  {state} states: {percent(r['accuracy'])} of {r['pairs']}")
    for h, r in report["per_height"].items():
        lines.append(f"  height {h}: {r['accuracy']:.2%} of {r['pairs']}")
    for label, r in report["per_margin"].items():
        if r["pairs"]:
            lines.append(f"  {label} from a rule's boundary: {r['accuracy']:.2%} of {r['pairs']}")
    for rule, r in report["per_rule"].items():
        near = r["near"]
        close = ""
        if near["pairs"]:
            close = f", {near['accuracy']:.2%} of {near['pairs']} within {NEAR_MM:g} mm"
        lines.append(f"  nearest rule {rule}: {r['accuracy']:.2%} of {r['pairs']}{close}")
    lines += [f"  {c['true']} -> {c['predicted']}: {c['count']}" for c in report["confusions"][:5]]
    return lines


def compare(
    data: Path, ckpts: list[Path], out: Path | None, device: str, threads: int
) -> tuple[dict[str, Any], list[str]]:
    """Score ``ckpts`` on the pairs of ``data`` none of them trained on, the first the
    reference; writes the report to ``out`` when given. The report and its summary lines;
    CommandError for repeated checkpoints, bad data or no common pair."""
    if len({c.resolve() for c in ckpts}) != len(ckpts):
        raise CommandError(
            f"compare needs two or more distinct classifiers, got {list(map(str, ckpts))}"
        )
    dev = command_device(device, threads)
    try:
        pairs, manifest, graph = load_pairs(data)
        entrants = [Entrant(str(c), *load_classifier(c, dev, len(graph))) for c in ckpts]
        report = compare_classifiers(entrants, graph, pairs, manifest, dev)
    except (DataError, ValueError, FileNotFoundError) as exc:
        raise CommandError(str(exc)) from None
    report = {"data": str(data), **report}
    lines = [f"{report['pairs']} common pairs ({report['flagged_pairs']} flagged) of {data}"]
    for name, r in report["classifiers"].items():
        at = r["margin_at_least"]
        beyond = "  ".join(
            f"{label}+ {percent(at[label]['accuracy'])}"
            for label in ("2 mm", "5 mm")
            if label in at
        )
        versus = ""
        if name in report["paired_with_reference"]:
            d = report["paired_with_reference"][name]["all"]
            diff, error = 100 * d["difference"], 100 * d["standard_error"]
            versus = f"  vs reference {diff:+.2f} +- {error:.2f} points"
        lines.append(
            f"  {name} ({report['splits'][name]}): {percent(r['accuracy'])}"
            f" +- {100 * r['standard_error']:.2f}  {beyond}  unflagged"
            f" {percent(r['unflagged']['accuracy'])}  flagged"
            f" {percent(r['flagged']['accuracy'])}{versus}"
        )
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2) + "\n")
        lines.append(f"wrote {out}")
    return report, lines
