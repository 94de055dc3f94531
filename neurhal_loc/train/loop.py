"""The training loop: AdamW, warm-up and step decay, validation each epoch with early stopping,
checkpoints every N steps and on stop, resumable, CSV logs; deterministic from the seed."""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import signal
import time
from pathlib import Path

import numpy as np
import torch

from ..data import load_dataset
from ..data.synthetic import SceneConfig, SyntheticScene
from ..errors import DatasetError
from ..model import architecture_class
from ..model.loss import nre_loss
from ..model.metrics import MapStatistics
from ..model.network import MapNetwork
from ..model.precision import autocast, resolve_precision
from ..model.weights import load_model
from ..stores.lock import OutputLock
from ..stores.newfile import create_new
from .config import DatasetSpec, TrainConfig
from .data import PairSampler, PairSource, collate

logger = logging.getLogger(__name__)

LAST, BEST = "last.pt", "best.pt"


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def lr_factor(epoch: float, warmup_epochs: float, halve_every: int) -> float:
    """Linear warm-up from 0.1x over ``warmup_epochs``, then halved every ``halve_every`` epochs."""
    warm = 0.1 + 0.9 * min(1.0, epoch / warmup_epochs) if warmup_epochs > 0 else 1.0
    return warm * 0.5 ** math.floor(epoch / halve_every)


# ---------------------------------------------------------------------------------------------
# Data preparation


def _texture_images(path: str | None, count: int = 24) -> list[np.ndarray]:
    if not path:
        return []
    ds = load_dataset(path)
    picks = np.linspace(0, len(ds) - 1, min(count, len(ds))).astype(int)
    return [ds.frames[i].load_color() for i in picks]


def ensure_synthetic(spec: DatasetSpec, image_size: tuple[int, int]) -> list[Path]:
    """Render the spec's scenes that are missing; a scene is complete once its scene.json exists
    (written last), so an interrupted render is redone."""
    root = Path(spec.path)
    folders = [root / f"scene-{spec.seed + i:05d}" for i in range(spec.scenes)]
    missing = [f for f in folders if not (f / "scene.json").is_file()]
    textures = _texture_images(spec.texture_images) if missing else []
    config = SceneConfig(frames=spec.frames, width=image_size[0], height=image_size[1])
    for n, folder in enumerate(missing, 1):
        seed = spec.seed + folders.index(folder)
        logger.info("rendering synthetic scene %s (%d/%d)", folder.name, n, len(missing))
        SyntheticScene.generate(seed, config, texture_images=textures).write(folder)
    return folders


def pair_sources(specs: list[DatasetSpec], image_size, cache_dir: Path) -> tuple[list[PairSource], list[float]]:
    sources, weights = [], []
    for spec in specs:
        folders = ensure_synthetic(spec, image_size) if spec.kind == "synthetic" else [Path(spec.path)]
        for folder in folders:
            sources.append(PairSource(load_dataset(folder), spec.overlap, cache_dir, spec.crop, spec.time_range,
                                      spec.max_frame_gap, spec.homography, spec.roll))
            weights.append(spec.weight / len(folders))
    return sources, weights


# ---------------------------------------------------------------------------------------------
# Checkpoints and logs


def save_checkpoint(path: Path, model: MapNetwork, optimizer, state: dict, config: TrainConfig) -> None:
    """Atomic: written beside, then renamed, so a kill never leaves a half checkpoint."""
    tmp = path.with_suffix(".tmp")
    with create_new(tmp, binary=True) as f:  # never through a link planted at the temporary path
        torch.save(
            {
                "model": model.state_dict(),
                "architecture": model.name,
                "model_config": model.conf_dict(),
                "optimizer": optimizer.state_dict() if optimizer is not None else None,
                "state": state,
                "train_config": config.to_dict(),
            },
            f,
        )
    os.replace(tmp, path)


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def _truncate_csv(path: Path, key: str, keep_at_most: float) -> None:
    """Drop log rows past the checkpoint being resumed, so logs never hold steps twice."""
    if not path.exists():
        return
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if float(r[key]) <= keep_at_most]
    if not rows:
        path.unlink()
        return
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


# ---------------------------------------------------------------------------------------------
# Validation


@torch.no_grad()
def validate(model: MapNetwork, samples, device, batch_size: int, precision: str = "fp32") -> tuple[float, dict]:
    was_training = model.training
    model.eval()
    plane = model.plane(samples[0].target.shape[1::-1])
    stats = MapStatistics(plane)
    losses, weights = [], []
    for i in range(0, len(samples), batch_size):
        batch = {k: v.to(device) for k, v in collate(samples[i : i + batch_size]).items()}
        with autocast(precision, device):
            log_maps = model(batch["source"], batch["target"], batch["keypoints"])
        loss, n = nre_loss(log_maps, batch["cells"], batch["valid"])
        losses.append(float(loss) * n["used"])
        weights.append(n["used"])
        stats.add(log_maps, batch["cells"], batch["labels"], batch["valid"])
    model.train(was_training)
    return sum(losses) / max(1, sum(weights)), stats.summary()


# ---------------------------------------------------------------------------------------------
# The loop


class TrainingStopped(Exception):
    """Training stopped on a signal after checkpointing: resumable, and not a finished run (the CLI exits
    128 + the signal's number, as a shell does, so that a scheduler can tell the two apart)."""

    def __init__(self, signum: int, step: int):
        self.signum, self.step = signum, step
        super().__init__(f"stopped by {signal.Signals(signum).name} at step {step}; resume with --resume")


class _StopFlag:
    """SIGTERM/SIGINT ask the loop to checkpoint and stop at the end of the current step."""

    def __init__(self):
        self.stop = False
        self.signum: int | None = None
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame):
        self.stop, self.signum = True, signum

    def __exit__(self, *exc):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def added_options(model: MapNetwork, initial_config: dict) -> set[str]:
    """The conf options of ``model`` that add parameters (its class's ``addable``) and that a checkpoint of
    ``initial_config`` has off."""
    wanted = model.conf_dict()
    return {option for option in model.addable if wanted.get(option) and not initial_config.get(option)}


def added_parameters(model: MapNetwork, initial_config: dict) -> set[str]:
    """Name prefixes of the parameters those options add."""
    return {prefix for option in added_options(model, initial_config) for prefix in model.addable[option]}


def is_added(name: str, added: set[str]) -> bool:
    """Whether parameter ``name`` lies under one of the prefixes ``added``."""
    return any(name.startswith(prefix) for prefix in added)


def _load_initial_weights(model: MapNetwork, path: Path, device) -> set[str]:
    """Fine-tuning: copy a checkpoint's weights into ``model``; its architecture and conf must match the
    config's, but for the additions (the class's ``addable``) the config switches on. Returns the added
    parameters' name prefixes."""
    if not path.is_file():
        raise DatasetError(path, "missing checkpoint named by init_from")
    initial, meta = load_model(path, device)  # a foreign or truncated file is a clear error there
    if meta["architecture"] != model.name:
        raise DatasetError(path, f"init_from checkpoint is a {meta['architecture']!r} network, the config asks for "
                           f"{model.name!r}")
    wanted = model.conf_dict()
    added = added_options(model, meta["model_config"])
    free = added | set(model.weightless)
    if {**meta["model_config"], **{k: wanted[k] for k in free}} != wanted:
        raise DatasetError(path, f"init_from checkpoint has model {meta['model_config']}, the config asks for {wanted}")
    missing, unexpected = model.load_state_dict(initial.state_dict(), strict=False)
    prefixes = added_parameters(model, meta["model_config"])
    if unexpected or any(not is_added(name, prefixes) for name in missing):
        raise DatasetError(path, f"init_from checkpoint does not fit the model: missing {missing}, unexpected {unexpected}")
    logger.info("initialised from %s (step %s)%s", path, meta["step"], f", adding {', '.join(sorted(added))}" if added else "")
    return prefixes


def train(config: TrainConfig, output: Path, resume: bool = False, progress=None) -> Path:
    """Train NeurHal; returns the path of the best checkpoint. ``progress(dict)`` is called each step.
    One run per output folder (a lock in it): two would overwrite each other's checkpoints and logs."""
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    lock = OutputLock(output / "train")
    try:
        return _train(config, output, resume, progress)
    finally:
        lock.release()


def _train(config: TrainConfig, output: Path, resume: bool, progress) -> Path:
    if (output / LAST).exists() and not resume:
        raise FileExistsError(f"{output} already holds a training run: pass --resume to continue it, or another --output")
    (output / "config.json").write_text(json.dumps(config.to_dict(), indent=1))
    torch.manual_seed(config.seed)
    device = resolve_device(config.device)
    precision = resolve_precision(config.precision, device)  # the train command says which
    data, opt = config.data, config.optim

    model = architecture_class(config.architecture)(config.model).to(device)
    added = None
    if config.init_from and not (resume and (output / LAST).exists()):
        added = _load_initial_weights(model, Path(config.init_from), device)
    if opt.train_added_only:  # the checkpoint's own weights stay as they are: only what the config adds learns
        if added is None:  # resuming: the weights come from the run's own checkpoint, what was added from init_from
            added = added_parameters(model, load_model(Path(config.init_from), device)[1]["model_config"])
        for name, p in model.named_parameters():
            p.requires_grad_(is_added(name, added))
    model.configure_training(opt)
    plane = model.plane(data.image_size)
    cache = output / "cache"
    sources, weights = pair_sources(data.train, data.image_size, cache)
    sampler = PairSampler(sources, weights, data.image_size, plane, data.keypoints_per_pair, config.seed, data.grid_cell)
    val_samples = []
    if data.validation:
        val_sources, val_weights = pair_sources(data.validation, data.image_size, cache)
        val_sampler = PairSampler(val_sources, val_weights, data.image_size, plane, data.keypoints_per_pair, config.seed + 7919)
        val_samples = [val_sampler.sample(0, k, jitter=False) for k in range(data.validation_pairs)]
    logger.info("training pairs: %s", ", ".join(f"{len(s)} in {Path(s.dataset.root).name}" for s in sources))

    decay, no_decay, scale = [], [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if name in model.fast_scalars:  # at the base rate Adam moves a scalar about lr a step: too slowly
            scale.append(p)
        else:
            (no_decay if p.ndim <= 1 else decay).append(p)  # no weight decay on norms, biases and lambda
    groups = [{"params": decay, "weight_decay": opt.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    if scale:
        groups.append({"params": scale, "weight_decay": 0.0, "lr_multiplier": opt.nn_scale_lr_factor})
    optimizer = torch.optim.AdamW(groups, lr=opt.lr)
    state = {"step": 0, "best_val": float("inf"), "best_epoch": -1, "epochs_without_improvement": 0, "wall_s": 0.0}
    resumed = resume and (output / LAST).exists()
    if resumed:
        try:  # tensors and plain data only: a file planted in the output folder cannot run code
            ckpt = torch.load(output / LAST, map_location=device, weights_only=True)
        except Exception as exc:
            raise DatasetError(output / LAST, f"cannot be resumed from ({type(exc).__name__}: {str(exc)[:200]})") from None
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        state = ckpt["state"]
        logger.info("resumed at step %d", state["step"])
    # Rows past the checkpoint resumed from, or on a fresh start every row of a run that stopped before
    # its first checkpoint, are dropped, so the logs never hold a step twice.
    _truncate_csv(output / "train_log.csv", "step", state["step"] - 1)  # rows hold the 0-based step done
    _truncate_csv(output / "val_log.csv", "step", state["step"] if resumed else -1)  # the step count validated at

    def validate_epoch(done_epoch: int) -> None:
        """Log the validation figures; keep the checkpoint as best.pt when it is the best so far."""
        val_loss, tasks = validate(model, val_samples, device, opt.batch_size, precision)
        vrow = {"epoch": done_epoch, "step": state["step"], "val_loss": val_loss}
        for task, s in sorted(tasks.items()):
            vrow[f"{task}_nre"] = s["nre_mean"]
            vrow[f"{task}_argmax_px"] = s["argmax_px_mean"]
        _append_csv(output / "val_log.csv", vrow)
        logger.info("epoch %d: validation NRE %.3f", done_epoch, val_loss)
        if val_loss < state["best_val"]:
            state.update(best_val=val_loss, best_epoch=done_epoch, epochs_without_improvement=0)
            save_checkpoint(output / BEST, model, None, state, config)
        else:
            state["epochs_without_improvement"] += 1

    if config.init_from and val_samples and state["step"] == 0:
        # Epoch 0 = the starting weights: a fine-tune's best.pt is never worse than what it started from.
        validate_epoch(0)

    total_steps = opt.epochs * opt.steps_per_epoch
    started = time.perf_counter()
    wall_at_start = state["wall_s"]
    # With train_added_only the checkpoint's part stays in eval mode, BatchNorm statistics included
    model.train(not opt.train_added_only)
    with _StopFlag() as flag:
        while state["step"] < total_steps:
            step = state["step"]
            epoch = step / opt.steps_per_epoch
            lr = opt.lr * lr_factor(epoch, opt.warmup_epochs, opt.halve_every_epochs)
            for group in optimizer.param_groups:
                group["lr"] = lr * group.get("lr_multiplier", 1.0)
            t0 = time.perf_counter()
            batch = {k: v.to(device) for k, v in collate([sampler.sample(step, k) for k in range(opt.batch_size)]).items()}
            with autocast(precision, device):  # the maps come out float32, so the loss is float32
                prediction = model.predict(batch)
            total, figures = model.loss(prediction, batch, opt)
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), opt.grad_clip)
            optimizer.step()
            state["step"] = step + 1
            state["wall_s"] = wall_at_start + time.perf_counter() - started
            row = {"step": step, "epoch": round(epoch, 4), "lr": lr, "loss": figures.pop("loss"), "used": figures.pop("used"),
                   "outside": figures.pop("outside"), "seconds": round(time.perf_counter() - t0, 3), **figures}
            _append_csv(output / "train_log.csv", row)
            if progress:
                progress({**row, "total_steps": total_steps})

            end_of_epoch = state["step"] % opt.steps_per_epoch == 0
            out_of_time = config.max_minutes is not None and state["wall_s"] - wall_at_start > 60 * config.max_minutes
            if end_of_epoch and val_samples:
                validate_epoch(state["step"] // opt.steps_per_epoch)
            if end_of_epoch or state["step"] % config.checkpoint_every_steps == 0 or flag.stop or out_of_time:
                save_checkpoint(output / LAST, model, optimizer, state, config)
            if flag.stop or out_of_time:
                logger.warning("stopping at step %d (%s); resume with --resume", state["step"], "signal" if flag.stop else "max_minutes")
                break
            if val_samples and state["epochs_without_improvement"] > opt.patience_epochs:
                logger.info("early stop: no validation improvement for %d epochs", opt.patience_epochs)
                break
        save_checkpoint(output / LAST, model, optimizer, state, config)
    if not (output / BEST).exists():
        save_checkpoint(output / BEST, model, None, state, config)
    if flag.signum is not None and state["step"] < total_steps:  # a signal during the last step: finished anyway
        raise TrainingStopped(flag.signum, state["step"])
    return output / BEST
