"""neurhal-loc: visual localization of low-overlap queries with NeurHal and the NRE estimator."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("neurhal-loc")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
