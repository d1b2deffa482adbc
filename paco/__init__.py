"""paco: parameter-compositional multi-task and continual RL on Meta-World."""

import os
from importlib import metadata

# OpenMP's default busy-waiting makes torch's small parallel ops stall for milliseconds on a
# shared or small CPU (an update ran ~50x slower on a busy 2-core machine). Must be set
# before torch is first imported; an explicit setting by the user wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

try:
    __version__ = metadata.version("paco")
except metadata.PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"


def load(path, best=False):
    """Load a checkpoint file, a run folder's newest checkpoint (with ``best=True``, its
    best one, ``checkpoints/best.ckpt``) or a shipped base by name (``"transfer"``), as a
    `paco.policy.Policy`."""
    from paco.policy import load as _load

    return _load(path, best)


def evaluate_policy(policy, episodes, seed=None, init_noise=None):
    """``paco eval``'s measurement of a loaded policy: ``episodes`` planned episodes per task,
    chosen by ``seed`` (default: ``paco eval``'s; see `paco.policy.evaluate_policy`)."""
    from paco.policy import evaluate_policy as _evaluate

    return _evaluate(policy, episodes, seed, init_noise)


__all__ = ["__version__", "evaluate_policy", "load"]
