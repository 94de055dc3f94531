"""Write a copy of a NeurHal checkpoint with the pruning heads of a run trained from it
(configs/neurhal-pruning-heads.toml: head.pruner.*, every other tensor the same) and the pruning threshold
match uses with them by default.

    python scripts/add_pruning_heads.py SHIPPED.pt RUN/last.pt OUT.pt --prune-below 0.2

The copy keeps what the starting file carries besides its tensors (network height, localize thresholds: the
maps are the same), takes the run's model configuration, training config and step, and stores every tensor
in float16 when the starting file does. Refused if any tensor of the starting file changed in the run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from neurhal_loc.model.weights import load_model

PREFIX = "head.pruner."


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("start", type=Path, help="the checkpoint the run started from (its init_from)")
    parser.add_argument("run", type=Path, help="the run's checkpoint")
    parser.add_argument("output", type=Path)
    parser.add_argument("--prune-below", type=float, required=True, help="match's default threshold with these heads")
    args = parser.parse_args()
    if not 0.0 <= args.prune_below < 1.0:
        raise SystemExit(f"--prune-below must be from 0 to below 1, got {args.prune_below}")
    start = torch.load(args.start, map_location="cpu", weights_only=True)
    run = torch.load(args.run, map_location="cpu", weights_only=True)
    added = {k: v for k, v in run["model"].items() if k.startswith(PREFIX)}
    if not added:
        raise SystemExit(f"{args.run}: no {PREFIX}* tensors (not a run with model.fitted_pruning)")
    dtype = next(iter(start["model"].values())).dtype
    for name, value in start["model"].items():
        if not torch.equal(run["model"][name].to(value.dtype), value):
            raise SystemExit(f"{args.run}: {name} differs from {args.start}: not a run that trained the heads alone")
    out = {key: value for key, value in start.items() if key not in ("model", "optimizer")}
    out.update(architecture=run["architecture"], model_config=run["model_config"], state=run["state"],
               train_config=run["train_config"], prune_below=args.prune_below)
    out["model"] = {**start["model"], **{k: v.to(dtype) for k, v in added.items()}}
    tmp = args.output.with_name(args.output.name + ".partial")
    torch.save(out, tmp)
    tmp.replace(args.output)
    meta = load_model(args.output)[1]  # it loads, and says what it is
    print(f"{args.output}: weights id {meta['weights_id']}, {len(added)} pruning tensors, prune below {meta['prune_below']}")


if __name__ == "__main__":
    main()
