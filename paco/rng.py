"""A run's random streams: seeding them, and capturing and restoring their state, so that a
resumed run (or an extension stage) draws what the uninterrupted one would have.

The state is plain data (tensors and JSON strings) that a checkpoint stores as it is.
"""

from __future__ import annotations

import json
import random
from typing import Any

import numpy as np
import torch


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python's and torch's streams, and return the run's NumPy generator: the streams
    a checkpoint saves (`rng_state`) and a resume restores."""
    random.seed(seed)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def rng_state(np_rng: np.random.Generator) -> dict[str, Any]:
    """Every random stream a resume must continue: torch's (the CUDA ones too, which draw the
    batches and the update's noise on a GPU), NumPy's run generator and Python's."""
    state = {
        "torch": torch.get_rng_state(),
        "numpy": json.dumps(np_rng.bit_generator.state),
        "python": json.dumps(random.getstate()),
    }
    if torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any], np_rng: np.random.Generator) -> None:
    """Put every stream `rng_state` captured back where it was."""
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():  # a GPU run resumed on a GPU
        for device, cuda_state in enumerate(state["cuda"][: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(cuda_state, device)
    np_rng.bit_generator.state = json.loads(state["numpy"])
    py = json.loads(state["python"])
    random.setstate((py[0], tuple(py[1]), py[2]))
