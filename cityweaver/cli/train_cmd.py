"""``cityweaver train``: parse options, train the model the dataset is for, report.

A roof dataset (``cityweaver dataset``, the default kind) trains the roof model
(:func:`cityweaver.train.roof.train_roof`); a mesh dataset (``--kind mesh``) the triangle-token
model (:func:`cityweaver.train.trainer.train`). Options left unset take that model's defaults.
"""

from __future__ import annotations

import json
import os

import click

from cityweaver.cli.common import handle_errors
from cityweaver.data.shards import read_manifest_kind
from cityweaver.train.roof import RoofTrainSettings, train_roof
from cityweaver.train.settings import TrainSettings
from cityweaver.train.trainer import train as run_training


@click.command("train")
@click.argument("dataset_dir", type=click.Path(exists=True, file_okay=False))
@click.option("-o", "--output", "run_dir", required=True, type=click.Path(file_okay=False),
              help="Run folder: checkpoints, config.json, model.safetensors, metrics.jsonl.")
@click.option("--config", "config", default="tiny", show_default=True,
              help="Model config: tiny, small, base, or a JSON file.")
@click.option("--steps", type=click.IntRange(min=1), help="Optimizer steps (default: one epoch).")
@click.option("--epochs", type=click.FloatRange(min=0, min_open=True),
              help="Epochs instead of steps.")
@click.option("--resume", is_flag=True, help="Continue the run in RUN_DIR exactly.")
@click.option("--init", "init", type=click.Path(exists=True),
              help="Start from this trained model's weights (same --config), with a fresh "
                   "optimizer and schedule: a second, longer run.")
@click.option("--device", default="auto", show_default=True,
              type=click.Choice(["auto", "cpu", "cuda"]))
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--image-encoder", default="cnn", show_default=True,
              help="cnn, clip:/local/dir (frozen) or clip-tune:/local/dir.")
@click.option("--batch-size", default=None, type=click.IntRange(min=1),
              help="Samples per step (default: roof 64, mesh 16).")
@click.option("--grad-accum", default=1, show_default=True, type=click.IntRange(min=1))
@click.option("--lr", default=None, type=float,
              help="Peak learning rate (default: roof 2e-3, mesh 1e-4).")
@click.option("--min-lr", default=None, type=float, help="Default: roof 2e-5, mesh 1e-5.")
@click.option("--warmup", default=100, show_default=True, type=click.IntRange(min=1))
@click.option("--eval-every", default=None, type=click.IntRange(min=1),
              help="Steps between validations (default: roof 500, mesh 100).")
@click.option("--save-every", default=None, type=click.IntRange(min=1),
              help="Checkpoint interval: a kill loses at most this many steps (default: roof "
                   "500, mesh 100).")
@click.option("--repeat", default="PLATEAU=3", show_default=True,
              help="roof: SOURCE=N,...: such training samples are seen N times an epoch.")
@click.option("--log-every", default=10, show_default=True, type=click.IntRange(min=1))
@click.option("--max-eval", default=512, show_default=True, type=click.IntRange(min=1),
              help="Validation samples used per evaluation.")
@click.option("--max-len", type=click.IntRange(min=16),
              help="Skip training samples longer than this (default: the config's max_len).")
@click.option("--augment", is_flag=True,
              help="Random rotation about z per sample (mesh, footprint and image together).")
@click.option("--no-images", is_flag=True, help="Ablation: every sample gets the no-image token.")
@click.option("--threads", default=None, type=click.IntRange(min=1),
              help="CPU threads (torch.set_num_threads; default: roof 1, mesh 2).")
@click.option("--precision", default="auto", show_default=True,
              type=click.Choice(["auto", "fp32", "bf16"]),
              help="Autocast: auto = bf16 on CUDA and on CPUs with native bf16, else fp32.")
@handle_errors
def train(dataset_dir: str, run_dir: str, config: str, steps: int | None, epochs: float | None,
          resume: bool, device: str, seed: int, image_encoder: str, batch_size: int | None,
          grad_accum: int, lr: float | None, min_lr: float | None, warmup: int,
          eval_every: int | None, save_every: int | None, repeat: str, log_every: int,
          max_eval: int, max_len: int | None, augment: bool, no_images: bool,
          threads: int | None, precision: str, init: str | None) -> None:
    """Train the model DATASET_DIR is for (from `cityweaver dataset`): the roof model on a
    roof dataset, the triangle-token model on a mesh dataset.

    \b
    Examples:
      cityweaver train ds -o runs/roof                         # the roof model, 16 epochs
      cityweaver train ds -o runs/roof --resume                # continue after a kill
      cityweaver train ds_mesh -o runs/tiny --config tiny --steps 2000 --lr 1e-3
      cityweaver train ds_mesh -o runs/tiny2 --init runs/tiny --steps 3000 --lr 3e-4
      torchrun --nproc_per_node 4 -m cityweaver train ds_mesh -o runs/base --config base
    """
    if read_manifest_kind(dataset_dir) == "roof":
        roof = RoofTrainSettings()
        rs = RoofTrainSettings(
            epochs=epochs or roof.epochs, batch_size=batch_size or roof.batch_size,
            lr=lr or roof.lr, min_lr=min_lr or roof.min_lr, warmup=warmup,
            use_images=not no_images, seed=seed, threads=threads or roof.threads,
            save_every=save_every or roof.save_every, eval_every=eval_every or roof.eval_every,
            repeat=repeat)
        final = train_roof(dataset_dir, run_dir, rs, resume)
        click.echo(f"cityweaver train: done, {json.dumps(final)}", err=True)
        return
    settings = TrainSettings(config=config, steps=steps, epochs=epochs,
                             batch_size=batch_size or 16, grad_accum=grad_accum, lr=lr or 1e-4,
                             min_lr=min_lr or 1e-5, warmup=warmup,
                             eval_every=eval_every or 100, save_every=save_every or 100,
                             log_every=log_every, max_eval=max_eval,
                             seed=seed, device=device, image_encoder=image_encoder,
                             use_images=not no_images, threads=threads or 2, augment=augment,
                             max_train_len=max_len, precision=precision, init=init)
    final = run_training(dataset_dir, run_dir, settings, resume=resume)
    if os.environ.get("RANK", "0") == "0":
        click.echo(f"cityweaver train: done, {json.dumps(final)}", err=True)
