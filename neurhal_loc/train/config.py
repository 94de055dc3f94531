"""Training configuration: a TOML or YAML file, read into dataclasses with defaults for everything.

Relative dataset paths are resolved against the config file's folder.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from types import UnionType
from typing import Union, get_args, get_origin, get_type_hints

from ..errors import DatasetError, UsageError
from ..model import ARCHITECTURES, architecture_class, build_conf
from ..model.loss import VISIBILITY_TARGETS
from ..model.paper import PaperConfig
from ..model.precision import PRECISIONS, device_problem
from .data import TRAINING_GRID_CELL
from .released import is_released, released_checkpoint


@dataclass
class DatasetSpec:
    path: str  # an RGB-D dataset folder, or where to render synthetic scenes
    kind: str = "folder"  # "folder" | "synthetic"
    weight: float = 1.0  # sampling weight
    overlap: tuple[float, float] = (0.02, 0.5)
    # share of pairs cut to windows at opposite edges (55-80% of the frame each): lower overlap, outpainted
    # keypoints on real images; for real datasets whose pairs all overlap much
    crop: float = 0.0
    # real sequences: the share of frames in capture order to use (split one walk into train and
    # validation halves), and the most frames apart a pair may be (drifting tracking on revisits)
    time_range: tuple[float, float] = (0.0, 1.0)
    max_frame_gap: int | None = None
    # share of pairs that are homographies of one real frame (identified and outpainted keypoints on
    # real appearance, ground truth extrapolated by the homography outside the image)
    homography: float = 0.0
    # the largest roll of a pair's target camera about its optical axis, degrees, drawn uniformly from -roll to
    # roll (train/data.py rolled_target): hand-held cameras roll; 0: none
    roll: float = 0.0
    # synthetic only: scenes rendered into path/scene-<seed> when missing
    scenes: int = 0
    frames: int = 40
    seed: int = 0
    texture_images: str | None = None  # a dataset whose colour frames texture half the surfaces


@dataclass
class DataConfig:
    image_size: tuple[int, int] = (320, 240)
    keypoints_per_pair: int = 128
    grid_cell: int = TRAINING_GRID_CELL
    train: list[DatasetSpec] = field(default_factory=list)
    validation: list[DatasetSpec] = field(default_factory=list)
    validation_pairs: int = 48


@dataclass
class OptimConfig:
    lr: float = 1e-3
    weight_decay: float = 0.1
    batch_size: int = 2
    epochs: int = 40
    steps_per_epoch: int = 200
    warmup_epochs: float = 3.0  # linear from 0.1 x lr
    halve_every_epochs: int = 8
    patience_epochs: int = 5  # early stopping on the validation loss
    grad_clip: float = 1.0
    # Single scalars that set how much of a term the maps take (the off-image branch's log scale) learn this
    # many times faster: at the base rate Adam moves them about lr per step (0.08 in 750 steps of lr 1e-4).
    nn_scale_lr_factor: float = 100.0
    # Weight of the visibility's cross-entropy against the covisibility labels (xfeat-lighterglue); 0 leaves
    # the visibility to learn from the NRE loss alone, which barely moved it (issue 14, run B).
    visibility_loss: float = 0.0
    # Weight of the NRE loss: 0 (with visibility_loss) teaches the visibility alone, as for the lighterglue
    # head, whose maps the NRE loss flattens at the poses' expense (model card, "Stage 7")
    nre_loss: float = 1.0
    # Weight of LightGlue's own matching loss on the lighterglue head's in-image maps (model/loss.py
    # assignment_loss), to fine-tune its layers (model.head_trainable) with the loss they were trained with;
    # the maps' temperature then stays as it starts.
    assignment_loss: float = 0.0
    # Weight of the pose contrast (train/hard_negatives.py): each pair's maps, summed over its keypoints as the
    # estimator sums them, against the wrong pose the estimator finds from them; and its temperature (mean nats)
    pose_contrast_loss: float = 0.0
    pose_contrast_temperature: float = 0.25
    # What that cross-entropy teaches: "identified" the covisibility label, "peak" whether the map's argmax
    # lies within 1.5 cells of the truth (model/loss.py visibility_targets)
    visibility_target: str = "identified"
    # Fine-tuning (init_from): train only the parameters the config adds to the checkpoint's architecture
    # (such as xfeat-lighterglue's outpaint_layers), every other weight as the checkpoint has it.
    train_added_only: bool = False


@dataclass
class TrainConfig:
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"  # fp32 | bf16 (autocast; maps and loss in float32) | auto: bf16 where the device runs it natively
    checkpoint_every_steps: int = 50
    max_minutes: float | None = None  # stop (with a checkpoint) after this much wall time
    # start from this checkpoint's weights (fresh optimiser and schedule): a path, or "git:COMMIT:PATH", the file as
    # that commit has it (train/released.py)
    init_from: str | None = None
    # the network: [model] architecture (a name in model.ARCHITECTURES) and its conf's values in [model]
    architecture: str = "paper"
    model: object = field(default_factory=PaperConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)

    def to_dict(self) -> dict:
        """As a config file has it: the architecture inside [model]."""
        d = asdict(self)
        d["model"] = {"architecture": d.pop("architecture"), **d["model"]}
        return d


# Values that must be above 0, or at least 0 (the rest of the numbers: any finite value of their type).
POSITIVE = {"lr", "batch_size", "epochs", "steps_per_epoch", "keypoints_per_pair", "grid_cell", "validation_pairs",
            "checkpoint_every_steps", "halve_every_epochs", "patience_epochs", "grad_clip", "nn_scale_lr_factor",
            "image_size", "frames", "dim", "heads", "stride", "max_minutes", "max_frame_gap",
            "pose_contrast_temperature"}
AT_LEAST_0 = {"weight_decay", "warmup_epochs", "weight", "scenes", "nre_loss", "visibility_loss", "assignment_loss",
              "pose_contrast_loss", "gamma", "cross_layers", "outpaint_layers"}


def _build(cls, values: object, where: Path, section: str = ""):
    """``cls`` from a config table, each value of its field's type and range; else a DatasetError naming the key."""
    if not isinstance(values, dict):
        raise DatasetError(where, f"{section or cls.__name__} must be a table of keys, got {values!r}")
    known = {f.name for f in fields(cls)}
    unknown = set(values) - known
    if unknown:
        raise DatasetError(where, f"unknown {cls.__name__} keys: {', '.join(sorted(unknown))}")
    hints = get_type_hints(cls)
    for key, value in values.items():
        problem = _value_problem(key, value, hints[key])
        if problem:
            raise DatasetError(where, f"{section + '.' if section else ''}{key} {problem}, got {value!r}")
    return cls(**values)


def _value_problem(key: str, value: object, hint: object) -> str | None:
    """What is wrong with a config value for a field typed ``hint`` (int, float, str, bool, a tuple of those,
    X | None), or None. Tables and lists of tables are checked where they are built."""
    options = [a for a in get_args(hint) if a is not type(None)] if get_origin(hint) in (Union, UnionType) else [hint]
    if value is None and len(options) < len(get_args(hint)):
        return None
    kind = options[0]
    if get_origin(kind) is tuple:
        items = get_args(kind)
        if not isinstance(value, (list, tuple)) or (Ellipsis not in items and len(value) != len(items)):
            return "must be a list of numbers" if Ellipsis in items else f"must be a list of {len(items)} numbers"
        problems = [_scalar_problem(key, v, items[0]) for v in value]
        return next((p for p in problems if p), None)
    if kind in (int, float, str, bool):
        return _scalar_problem(key, value, kind)
    return None


def _scalar_problem(key: str, value: object, kind: type) -> str | None:
    if kind is bool:
        return None if isinstance(value, bool) else "must be true or false"
    if kind is str:
        return None if isinstance(value, str) else "must be a string"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and not isinstance(value, int)):
        return "must be an integer" if kind is int else "must be a number"
    if not math.isfinite(value):
        return "must be a finite number"
    if key in POSITIVE and value <= 0:
        return "must be above 0"
    if key in AT_LEAST_0 and value < 0:
        return "must be at least 0"
    return None


def config_from_dict(doc: dict, where: Path, base: Path | None = None) -> TrainConfig:
    doc = dict(doc)
    base = base or where.parent

    def spec(d: dict) -> DatasetSpec:
        s = _build(DatasetSpec, d, where, "a [[data.train]] or [[data.validation]] entry")
        s.overlap = tuple(s.overlap)
        s.time_range = tuple(s.time_range)
        if not (0.0 <= s.time_range[0] < s.time_range[1] <= 1.0):
            raise DatasetError(where, f"time_range is a share of the sequence, 0 <= start < end <= 1; got {s.time_range!r} for {s.path}")
        if not 0.0 <= s.homography <= 1.0:
            raise DatasetError(where, f"homography is a share of pairs, between 0 and 1; got {s.homography!r} for {s.path}")
        s.path = str((base / s.path).resolve()) if not Path(s.path).is_absolute() else s.path
        if s.texture_images and not Path(s.texture_images).is_absolute():
            s.texture_images = str((base / s.texture_images).resolve())
        if s.kind not in ("folder", "synthetic"):
            raise DatasetError(where, f"dataset kind must be 'folder' or 'synthetic', got {s.kind!r}")
        if not 0.0 <= s.roll <= 180.0:
            raise DatasetError(where, f"roll is the largest roll in degrees, from 0 to 180; got {s.roll!r} for {s.path}")
        if not 0.0 <= s.crop <= 1.0:
            raise DatasetError(where, f"crop is a share of pairs, between 0 and 1; got {s.crop!r} for {s.path}")
        if not 0.0 <= s.overlap[0] < s.overlap[1] <= 1.0:
            raise DatasetError(where, f"overlap is a range of shares, 0 <= low < high <= 1; got {s.overlap!r} for {s.path}")
        if s.kind == "synthetic" and s.scenes < 1:
            raise DatasetError(where, f"a synthetic dataset renders at least 1 scene; got scenes = {s.scenes!r} for {s.path}")
        return s

    data = doc.pop("data", {})
    if not isinstance(data, dict):
        raise DatasetError(where, f"data must be a table of keys ([data]), got {data!r}")
    data = dict(data)
    entries = {key: data.pop(key, []) for key in ("train", "validation")}
    for key, value in entries.items():
        if not isinstance(value, list):
            raise DatasetError(where, f"data.{key} must be a list of tables ([[data.{key}]] entries), got {value!r}")
    train = [spec(d) for d in entries["train"]]
    validation = [spec(d) for d in entries["validation"]]
    data_cfg = _build(DataConfig, data, where, "data")
    data_cfg.image_size = tuple(data_cfg.image_size)
    data_cfg.train, data_cfg.validation = train, validation
    if not train:
        raise DatasetError(where, "no training dataset ([[data.train]] entries)")
    architecture, model = _model(doc.pop("model", {}), where)
    if any(side % model.stride for side in data_cfg.image_size):
        raise DatasetError(where, f"data.image_size {list(data_cfg.image_size)} must be multiples of model.stride "
                                  f"({model.stride})")
    optim = _build(OptimConfig, doc.pop("optim", {}), where, "optim")
    if "architecture" in doc:
        raise DatasetError(where, "architecture belongs in the [model] table (model.architecture)")
    cfg = _build(TrainConfig, doc, where)
    losses = {"nre_loss": optim.nre_loss, "visibility_loss": optim.visibility_loss, "assignment_loss": optim.assignment_loss,
              "pose_contrast_loss": optim.pose_contrast_loss}
    if min(losses.values()) < 0 or not any(losses.values()):
        raise DatasetError(where, "optim's losses (nre_loss, visibility_loss, assignment_loss, pose_contrast_loss) must be at least 0 "
                                  f"and not all 0, got {', '.join(f'{k} = {v!r}' for k, v in losses.items())}")
    own = architecture_class(architecture).losses
    if other := next((name for name, weight in losses.items() if weight and name not in own), None):
        raise DatasetError(where, f"optim.{other} is not a loss of architecture {architecture!r} (its losses: "
                                  f"{', '.join(own)})")
    if optim.visibility_target not in VISIBILITY_TARGETS:
        raise DatasetError(where, f"optim.visibility_target must be one of {', '.join(VISIBILITY_TARGETS)}, "
                                  f"got {optim.visibility_target!r}")
    if optim.train_added_only and not cfg.init_from:
        raise DatasetError(where, "optim.train_added_only needs init_from (the checkpoint whose weights stay fixed)")
    if cfg.device != "auto" and (problem := device_problem(cfg.device)):
        raise DatasetError(where, f"device {problem}")
    if cfg.precision not in PRECISIONS:
        raise DatasetError(where, f"precision must be one of {', '.join(PRECISIONS)}, got {cfg.precision!r}")
    if cfg.init_from and is_released(cfg.init_from):
        cfg.init_from = str(released_checkpoint(cfg.init_from, base, where))
    elif cfg.init_from and not Path(cfg.init_from).is_absolute():
        cfg.init_from = str((base / cfg.init_from).resolve())
    cfg.architecture, cfg.model, cfg.data, cfg.optim = architecture, model, data_cfg, optim
    return cfg


def _model(table: object, where: Path) -> tuple[str, object]:
    """(architecture, its conf) from the [model] table, each value of its field's type and range."""
    if not isinstance(table, dict):
        raise DatasetError(where, f"model must be a table of keys ([model]), got {table!r}")
    table = dict(table)
    architecture = table.pop("architecture", TrainConfig.architecture)
    try:
        cls = architecture_class(architecture)
    except UsageError:
        raise DatasetError(where, f"model.architecture must be one of {', '.join(ARCHITECTURES)}, got {architecture!r}") from None
    _build(cls.Conf, table, where, "model")  # each value of its field's type and range, named if not
    return architecture, build_conf(architecture, table, where)


def load_config(path: str | Path) -> TrainConfig:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "missing training config")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            import tomllib

            doc = tomllib.loads(text)
        elif path.suffix in (".yaml", ".yml"):
            import yaml

            doc = yaml.safe_load(text) or {}
        else:
            raise DatasetError(path, "config must be .toml, .yaml or .yml")
    except DatasetError:
        raise
    except Exception as exc:  # tomllib / yaml parse errors
        raise DatasetError(path, f"cannot parse config ({exc})") from None
    return config_from_dict(doc, path)
