"""Write a copy of a NeurHal checkpoint with options of its architecture changed that add no parameters (e.g.
gamma, the plane's padding: the paper's ablation at gamma = 0), every tensor kept as it is.

    python scripts/set_model_options.py IN.pt OUT.pt gamma=0.0

Values are read as TOML values (3 is an integer, 3.0 a float, true a boolean, anything else a string).
The copy is refused if the options ask for parameters the checkpoint does not have, or if they are not a
valid model configuration. Thresholds calibrated on the old options are dropped: recalibrate them
(scripts/calibrate_thresholds.py).
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import torch

from neurhal_loc.errors import DatasetError
from neurhal_loc.model import architecture_class, build_conf, legacy_conf


def parse_option(text: str) -> tuple[str, object]:
    name, sep, value = text.partition("=")
    if not sep:
        raise SystemExit(f"option {text!r}: expected NAME=VALUE")
    try:
        return name, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return name, value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("output", type=Path)
    parser.add_argument("options", nargs="+", help="NAME=VALUE")
    args = parser.parse_args()
    ckpt = torch.load(args.checkpoint, map_location="cpu", weights_only=True)
    options = dict(map(parse_option, args.options))
    architecture, stored = ckpt.get("architecture"), ckpt["model_config"]
    if architecture is None:  # from before the registry
        architecture, stored = legacy_conf(stored, args.checkpoint)
    names = architecture_class(architecture).Conf.__dataclass_fields__
    unknown = [name for name in options if name not in names]
    if unknown:
        raise SystemExit(f"not options of architecture {architecture!r}: {', '.join(unknown)}")
    try:
        config = build_conf(architecture, dict(stored, **options), args.checkpoint)
        model = architecture_class(architecture)(config)
    except (DatasetError, ValueError) as exc:
        raise SystemExit(f"not a valid model configuration: {exc}") from None
    wanted = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    held = {k: tuple(v.shape) for k, v in ckpt["model"].items()}
    if wanted != held:
        changed = sorted(k for k in wanted.keys() | held.keys() if wanted.get(k) != held.get(k))
        raise SystemExit(f"these options change the parameters ({', '.join(changed)}): train instead")
    ckpt["architecture"], ckpt["model_config"] = architecture, model.conf_dict()
    if ckpt.pop("localize_defaults", None):
        print("thresholds calibrated on the old options dropped: recalibrate them")
    torch.save(ckpt, args.output)
    print(f"{args.output}: {', '.join(args.options)}")


if __name__ == "__main__":
    main()
