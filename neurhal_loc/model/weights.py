"""Loading NeurHal checkpoints: the weights shipped in the package, or any ``train`` checkpoint."""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path

import torch

from ..errors import DatasetError, UsageError
from ..geometry import Size, default_network_size
from ..localization import check_calibrated_thresholds
from ..stores.hdf5 import HDF5_SIGNATURE
from . import SHIPPED, network_from_stored
from .network import MapNetwork


def weights_identity(path: Path) -> str:
    """Short content hash of a checkpoint file, to record which weights made a result."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


PICKLE_PROTOCOL_2_OR_LATER = 0x80  # the first byte of a legacy (non-zip) torch.save file
ZIP_SIGNATURE = b"PK\x03\x04"  # torch.save's own format; a cut one lacks its central directory: torch names that


def _refuse_other_file_kinds(path: Path) -> None:
    """A file that is no torch file at all (torch's own error would call it a checkpoint holding Python objects)."""
    try:
        with path.open("rb") as f:
            head = f.read(len(HDF5_SIGNATURE))
    except OSError as exc:
        raise DatasetError(path, f"cannot be read ({exc.strerror or exc})") from None
    if head.startswith(ZIP_SIGNATURE) or head[:1] == bytes([PICKLE_PROTOCOL_2_OR_LATER]):
        return
    if not head:
        raise DatasetError(path, "not a NeurHal checkpoint: the file is empty")
    kind = " (it is an HDF5 file: a maps or matches store?)" if head == HDF5_SIGNATURE else ""
    raise DatasetError(path, f"not a NeurHal checkpoint: not a file torch.save writes{kind}")


def load_model(path: str | Path | None = None, device: str | torch.device = "cpu") -> tuple[MapNetwork, dict]:
    """(model in eval mode, checkpoint metadata) from ``path`` (default: the shipped weights)."""
    path = Path(path) if path is not None else SHIPPED
    if not path.is_file():
        raise DatasetError(path, "missing NeurHal weights" + (" (the package ships none yet)" if path == SHIPPED else ""))
    _refuse_other_file_kinds(path)
    try:
        # weights_only: tensors and plain data only, so a crafted file cannot run code while it is read
        ckpt = torch.load(path, map_location=device, weights_only=True)
        model = network_from_stored(ckpt.get("architecture"), ckpt["model_config"], path)
        model.load_state_dict(ckpt["model"])
    except ImportError as exc:  # weights on a trunk from a wheel that is not installed (trunk = "xfeat")
        raise UsageError(f"{path}: {exc}") from None
    except DatasetError:  # a retired option, named with the commit that loads it
        raise
    except pickle.UnpicklingError:  # it holds Python objects: refused before any of them is built
        raise DatasetError(path, "not a NeurHal checkpoint: it holds Python objects besides tensors and plain data, "
                           "which are never loaded (they could run code)") from None
    except Exception as exc:  # a truncated or foreign file
        raise DatasetError(path, f"not a NeurHal checkpoint ({type(exc).__name__}: {str(exc)[:200]})") from None
    bad = next((name for name, t in ckpt["model"].items() if t.is_floating_point() and not torch.isfinite(t).all()), None)
    if bad is not None:  # a diverged run's file: every map would be NaN and store no cell, silently
        raise DatasetError(path, f"its weights hold NaN or infinite values ({bad}): a diverged training run?")
    meta = {
        "weights": str(path),
        "weights_id": weights_identity(path),
        "architecture": model.name,
        "model_config": model.conf_dict(),  # with every field, defaults for those added since it was saved
        "step": (ckpt.get("state") or {}).get("step"),
        "image_size": ((ckpt.get("train_config") or {}).get("data") or {}).get("image_size"),
        # the network input height match and model validate use by default, measured on real pairs
        # (scripts/calibrate_thresholds.py --network-height); None: the training height
        "network_height": ckpt.get("network_height"),
        # localize thresholds calibrated on these weights (scripts/calibrate_thresholds.py); {} if never
        "localize_defaults": dict(check_calibrated_thresholds(ckpt.get("localize_defaults") or {}, path)),
    }
    return model.to(device).eval(), meta


def weights_network_size(meta: dict, image_size: Size) -> Size:
    """The network input size these weights (``meta`` from load_model) run at by default on images of
    ``image_size``: their network height, else their training height, at the images' aspect."""
    return default_network_size(image_size, meta["image_size"], meta["model_config"]["stride"], meta["network_height"])
