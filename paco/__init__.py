"""paco: parameter-compositional multi-task and continual RL on Meta-World."""

from importlib import metadata

try:
    __version__ = metadata.version("paco")
except metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"


def load(path):
    """Load a checkpoint file, or a run folder's newest checkpoint, as a `paco.policy.Policy`."""
    from paco.policy import load as _load

    return _load(path)


__all__ = ["__version__", "load"]
