"""`meter-edge train`: the paper's training recipe; under torchrun, DDP."""
import shlex
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from ..cards import DATASETS, checkpoint_card_path
from ..datasets import FORMAT_NAMES, FORMATS
from ..loss_weights import STRUCTURE_WEIGHT_PER_UNIT, LossWeights
from ..recipe import EPOCHS, RECIPE, recipe_help
from . import _common as c

Format = Enum("Format", {n: n for n in FORMAT_NAMES}, type=str)
Device = Enum("Device", {"cpu": "cpu", "cuda": "cuda"}, type=str)


def _loss_weights_help() -> str:
    """The balanced loss's default weights, per card unit (from meter_edge.loss_weights)."""
    per_card = ["%g for %s (%s)" % (STRUCTURE_WEIGHT_PER_UNIT[d.output_unit], d.output_unit, d.name)
                for d in DATASETS.values()]
    return "lambda1 %g, lambda2 = lambda3 = %s" % (LossWeights.lambda1, ", ".join(per_card))


def _crops_help() -> str:
    """The validation crop per data format (each reader's default_crop, as eval takes it)."""
    by_crop = {}  # type: dict
    for f in FORMATS.values():
        by_crop.setdefault(f.reader.default_crop or "none", []).append(f.name)
    return "; ".join("%s for %s" % (crop, ", ".join(names))
                     for crop, names in sorted(by_crop.items(), key=lambda kv: kv[0] == "none"))


HELP = (
    "Train or fine-tune METER with the paper's recipe: " + recipe_help() + ", the balanced loss (" + _loss_weights_help() + "), the default + shifting-strategy "
    "augmentation, validation with the paper's metrics every epoch (crop, as eval: " + _crops_help() + ").\n\n"
    "The card (input normalization, output unit, input size) is --dataset's, else the data format's; --weights "
    "with a card of their own (an official checkpoint, or one train wrote a card for) of another dataset than "
    "the format's need --dataset; a --dataset other than the weights' fine-tunes them for another card "
    "(noted).\n\n"
    "The best epoch (lowest validation RMSE) is kept at --output as a plain state dict in the "
    "official layout (loads in every meter-edge command and the authors' code), with its model card "
    "in OUTPUT.card.json (the dataset, input size and units it was trained for: export, check and eval "
    "read it); OUTPUT.resume holds the optimizer state and the run's settings for --resume; "
    "OUTPUT.log.jsonl one JSON line per epoch. "
    "--batch-size is the global batch; several GPUs or CPU processes: run under torchrun.\n\n"
    "--resume continues the run with its own card, batch, lr schedule, seed, validation split or set, "
    "augmentation and log: leave those options out (or repeat them unchanged); a different value is refused "
    "(the log may move). After Ctrl-C, the same command with --resume (instead of --weights, and without --overwrite) "
    "continues from the next epoch.\n\n"
    "Examples:\n\n"
    "  meter-edge train --data nyu_data/data/nyu2_train.csv --format nyu-csv --variant xxs --output xxs.pt\n\n"
    "  meter-edge train --data my_robot --format folder --variant xxs --weights nyu-xxs --epochs 10 "
    "--batch-size 16 --lr 1e-4 --output robot_xxs.pt\n\n"
    "  meter-edge train --data my_robot --format folder --variant xxs --output robot_xxs.pt --epochs 20 --resume\n\n"
    "  torchrun --nproc_per_node 2 -m meter_edge train --data my_robot --format folder --variant xxs --output x.pt\n"
)


def register(app: typer.Typer) -> None:
    @c.command(app, "train", help=HELP)
    def train_(
        data: Path = typer.Option(..., "--data", help="Training data folder (or list/CSV file)."),
        format: Format = typer.Option(..., "--format", "-f", help="Dataset format."),
        variant: c.Variant = typer.Option(..., "--variant", "-v", help="Model size."),
        dataset: Optional[c.Dataset] = typer.Option(None, "--dataset", "-d", help="Card: nyu (cm, standardized "
                                                    "input) or kitti (dm, x/255); default from --format (needed "
                                                    "when the --weights' card is another; on --resume the "
                                                    "run's)."),
        epochs: int = typer.Option(EPOCHS, "--epochs", help="Epochs in all, resumed ones included (the paper: %d)."
                                 % EPOCHS),
        batch_size: Optional[int] = typer.Option(None, "--batch-size", "-b", help="Global batch size (default "
                                                 "%d, the paper's; on --resume the run's)." % RECIPE["batch_size"]),
        lr: Optional[float] = typer.Option(None, "--lr", help="Initial learning rate (default %g, the paper's; "
                                           "on --resume the run's)." % RECIPE["lr"]),
        lr_step: Optional[int] = typer.Option(None, "--lr-step", help="Multiply the lr by %g every N epochs "
                                              "(default %d; on --resume the run's)."
                                              % (RECIPE["lr_gamma"], RECIPE["lr_step_epochs"])),
        weights: Optional[str] = typer.Option(None, "--weights", "-w", help="Initial weights: path or official name."),
        output: Optional[Path] = typer.Option(None, "--output", "-o",
                                              help="Best checkpoint (default meter_xxs_nyu.pt for xxs and nyu; on "
                                                   "--resume the one such name with a resume file)."),
        resume: bool = typer.Option(False, "--resume", help="Continue from OUTPUT.resume (appends to the log)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Start over even if OUTPUT, OUTPUT.resume or "
                                       "the log exist (not with --resume); they are replaced at the new run's "
                                       "first checkpoint."),
        device: Device = typer.Option("cpu", "--device", help="cpu or cuda."),
        input_size: Optional[str] = typer.Option(None, "--input-size", help="HxW (default: the --weights' "
                                                 "card's while their dataset is kept, else the dataset's, "
                                                 "192x256 NYU, 192x636 KITTI; on --resume the run's)."),
        val_data: Optional[Path] = typer.Option(None, "--val-data", help="Separate validation data (on "
                                                "--resume the run's). kitti: a folder holding one list, or the "
                                                "list file (--list is --data's; --depth-root serves both)."),
        val_format: Optional[Format] = typer.Option(None, "--val-format", help="Format of --val-data "
                                                    "(default: --format)."),
        val_fraction: Optional[float] = typer.Option(None, "--val-fraction", help="Hold out this fraction of "
                                                     "--data for validation (default 0.1; 0: validate on the "
                                                     "training pairs; on --resume the run's); not with "
                                                     "--val-data."),
        augment: Optional[bool] = typer.Option(None, "--augment/--no-augment", help="Augmentation on or off "
                                               "(default on; on --resume the run's)."),
        workers: int = typer.Option(0, "--workers", help="Data loader worker processes."),
        seed: Optional[int] = typer.Option(None, "--seed", help="Seed of init, shuffling and augmentation "
                                           "(default 0; on --resume the run's)."),
        log: Optional[Path] = typer.Option(None, "--log", help="JSON-lines log (default OUTPUT.log.jsonl; on "
                                           "--resume the run's)."),
        depth_scale: Optional[float] = typer.Option(None, "--depth-scale",
                                                    help="Stored depth value per metre (formats folder, icl, redwood, tum); "
                                                         "needed for float or 8-bit depth in folder."),
        list_file: Optional[Path] = typer.Option(None, "--list", help="kitti: the Eigen split file list."),
        indices: Optional[Path] = typer.Option(None, "--indices", help="nyu-mat: text file of the images to train "
                                               "on, 1-based as splits.mat's trainNdxs (the 795 training images)."),
        depth_root: Optional[Path] = typer.Option(None, "--depth-root",
                                                  help="kitti: ground-truth root folder (default: --data)."),
        as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress output."),
    ) -> None:
        from ..sizes import parse_input_size
        from ..train import TrainConfig, TrainingInterrupted, default_output, resume_output, train

        fmt = c.enum_value(format)
        if output is not None:
            out = output
        elif resume and not overwrite and not weights and dataset is None:  # (with those, train refuses)
            out = resume_output(c.enum_value(variant), fmt)  # the run under whichever dataset's name it has
        else:
            out = default_output(c.enum_value(variant), c.enum_value(dataset), fmt, weights)
        cfg = TrainConfig(
            data=str(data), format=fmt, variant=c.enum_value(variant), output=str(out),
            dataset=c.enum_value(dataset), epochs=epochs, batch_size=batch_size, lr=lr, lr_step_epochs=lr_step,
            weights=weights, resume=resume, overwrite=overwrite, device=c.enum_value(device),
            input_size=parse_input_size(input_size) if input_size else None,
            val_data=str(val_data) if val_data else None, val_format=c.enum_value(val_format),
            val_fraction=val_fraction, augment=augment, workers=workers, seed=seed,
            log=str(log) if log else None,
            dataset_options={k: v for k, v in (("depth_scale", depth_scale), ("list_file", list_file),
                                               ("depth_root", depth_root), ("index_file", indices)) if v is not None})
        show = not quiet and not as_json
        try:
            if show and sys.stderr.isatty():
                result = _train_with_bar(cfg, train)
            else:
                result = train(cfg, on_epoch=_print_epoch if show else None, on_note=None if as_json else _print_note)
        except TrainingInterrupted as exc:
            raise c.fail(str(exc), 130) from None
        if result.rank != 0:  # under torchrun only rank 0 reports
            return
        summary = {"output": str(result.output), "best_epoch": result.best_epoch,
                   "best_val_rmse_m": result.best_metric, "epochs_run": result.epochs_run,
                   "card": str(checkpoint_card_path(result.output)), "resume": str(result.resume_path),
                   "log": str(result.log_path), "notes": result.notes}
        if as_json:
            c.print_json(summary)
            return
        typer.echo("best epoch %d: val RMSE %.4f m -> %s" % (result.best_epoch, result.best_metric, result.output))
        typer.echo("card %s, resume file %s, log %s" % (checkpoint_card_path(result.output), result.resume_path,
                                                       result.log_path))
        if result.card is not None:
            typer.echo("export it: meter-edge export --variant %s --weights %s"
                       % (result.card.variant, shlex.quote(str(result.output))))


def _print_note(note: str) -> None:
    sys.stderr.write("note: %s\n" % note)
    sys.stderr.flush()


def _print_epoch(r) -> None:
    t, v = r["train"], r["val"]
    sys.stderr.write("epoch %d  lr %.2e  loss %.3f (depth %.3f grad %.3f norm %.3f ssim %.3f)  val RMSE %.4f m "
                     "REL %.4f d1 %.4f%s\n" % (r["epoch"], r["lr"], t["loss"], t["depth"], t["grad"], t["norm"],
                                               t["ssim"], v["rmse_m"], v["rel"], v["delta1"],
                                               "  *best" if r["best"] else ""))
    sys.stderr.flush()


def _train_with_bar(cfg, train):
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True)
    with Progress(TextColumn("epoch {task.fields[epoch]}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[terms]}"), TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task("train", total=None, epoch="-", terms="")

        def on_step(s):
            bar.update(task, completed=s["step"], total=s["steps"], epoch="%d/%d" % (s["epoch"], s["epochs"]),
                       terms="loss %.2f depth %.2f grad %.2f norm %.2f ssim %.2f"
                             % (s["loss"], s["depth"], s["grad"], s["norm"], s["ssim"]))

        def on_epoch(r):
            bar.console.print("epoch %d  loss %.3f  val RMSE %.4f m  REL %.4f  d1 %.4f%s" % (
                r["epoch"], r["train"]["loss"], r["val"]["rmse_m"], r["val"]["rel"], r["val"]["delta1"],
                "  *best" if r["best"] else ""))

        def on_note(n):
            bar.console.print("note: %s" % n, markup=False, highlight=False)

        return train(cfg, on_step=on_step, on_epoch=on_epoch, on_note=on_note)
