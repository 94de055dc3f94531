"""neurhal-loc: visual localization of low-overlap queries with NeurHal and the NRE estimator.

The stages as functions, each ``stage(inputs..., output, options, executor=None, progress=None)``
with a frozen options dataclass that holds every default (the command line is built from the same
dataclasses)::

    from neurhal_loc import LocalizeOptions, MatchOptions, evaluate, load_dataset, localize, match

Names are imported on first use, so ``import neurhal_loc`` stays cheap (no torch until a stage needs it).
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("neurhal-loc")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

# public name -> the module that defines it ("module:name" where the module calls it otherwise)
_EXPORTS = {
    # data: RGB-D datasets, query sets, synthetic scenes
    "Dataset": "data.dataset", "Frame": "data.frame", "load_dataset": "data.layouts", "load_queries": "data.queries",
    "load_references_and_queries": "data.queries", "render_scene": "data.synthetic", "SceneConfig": "data.synthetic",
    # pairs
    "Selection": "pairs", "select_frames": "pairs", "exhaustive_pairs": "pairs", "pose_pairs": "pairs",
    "overlap_bin_pairs": "pairs", "retrieval_pairs": "retrieval", "read_pairs": "stores.pairs", "write_pairs": "stores.pairs",
    "make_pairs": "pairs", "PairsSummary": "pairs", "PosePairsOptions": "pairs", "OverlapPairsOptions": "pairs",
    "RetrievalOptions": "retrieval", "check_poses": "pose_check", "PoseCheckOptions": "pose_check",
    # stages
    "match": "matching", "MatchOptions": "matching", "MatchSummary": "matching",
    "localize": "localization", "LocalizeOptions": "localization", "LocalizeSummary": "localization",
    "evaluate": "evaluation", "EvaluateOptions": "evaluation",
    "train_model": "train.loop:train", "load_config": "train.config",  # neurhal_loc.train is the subpackage
    "ExecutorOptions": "execution",
    # stores and weights
    "MapsReader": "stores.maps", "outpainted_nll": "model.outpainting", "read_matches": "stores.matches", "read_results": "stores.results", "load_model": "model.weights",
    # errors
    "DatasetError": "errors", "UsageError": "errors",
}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'neurhal_loc' has no attribute {name!r}")
    module, _, attribute = _EXPORTS[name].partition(":")
    value = getattr(import_module(f".{module}", __name__), attribute or name)
    globals()[name] = value  # once imported, a plain attribute
    return value
