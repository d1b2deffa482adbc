"""Speed code, kept apart from the algorithm: nothing here changes what an update computes.

- `flush_subnormals`: x86 flush-to-zero, on as soon as paco is imported.
- `threads_for`: small CPU work runs on one thread (`SMALL_WORK`); `one_blas_thread` does the
  same for NumPy's bundled BLAS around the env loops.
- `NumpyActor`: the actor's one-sample forward in NumPy, for acting on CPU. It checks itself
  against the torch actor whenever the parameters change shape, so a network without a NumPy
  forward in its `paco.nn.NetworkSpec`, or one that does not match it, acts in torch (with a
  warning for the latter).
- `GraphedUpdate`: the whole update replayed from one captured CUDA graph.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from threadpoolctl import ThreadpoolController
from torch import Tensor

from paco.nn import Actor, NetworkSpec, actor_log_std

SMALL_WORK = 1 << 25
"""Multiply-adds per layer (samples × widest layer²) up to which `MultiTaskSAC.act` and
`MultiTaskSAC.update` run their CPU ops on one thread: such ops are too small to gain from
more, and on a busy machine every parallel region can wait milliseconds for a core. The
`quick` preset (384 × 128²) falls under it; at 384 × 256² on an idle 2-core CPU, training
ran at 163 env steps/s on one thread against 101 on two."""
PARITY_TOLERANCE = dict(rtol=1e-4, atol=1e-5)
"""How close `NumpyActor`'s mean and log-std must be to the torch actor's on a probe input
(the two sum in different orders, so not bit for bit)."""


def flush_subnormals() -> bool:
    """Make this thread's CPU arithmetic treat subnormal floats as zero (x86 FTZ and DAZ).

    As a run trains, Adam's moments of parameters with tiny or no gradients decay into the
    subnormal range (below 1.2e-38), and each operation on such a value costs tens to
    hundreds of cycles on x86: a trained quick-size agent's update ran 35 % slower than a
    fresh one's. Flushing them to zero changes results only in those last bits, and runs
    still repeat exactly from a seed. The flags belong to a thread: NumPy (`NumpyActor`) and
    MuJoCo, which run in the calling thread, flush too, and threads started later, such as
    torch's intra-op workers, inherit them. That is why this runs when this module is first
    imported (by `paco.agent`), before torch's worker threads exist. Returns whether torch's
    workers flush too (False where they were started before, by torch work done ahead of
    importing paco).
    """
    if not torch.set_flush_denormal(True):  # a CPU without FTZ/DAZ: nothing to do
        return True
    # 1.5e-39 from its bits (a float literal would already be flushed as it is converted),
    # on enough elements that torch splits the multiplication over its worker threads
    subnormal = torch.full((1 << 17,), 1 << 20, dtype=torch.int32).view(torch.float32)
    return not bool((subnormal * 1.0).any())


if not flush_subnormals():
    warnings.warn("torch's CPU worker threads were started before paco was imported, so they keep "
                  "slow subnormal arithmetic; import paco before running torch work", stacklevel=2)


@contextlib.contextmanager
def _one_thread() -> Iterator[None]:
    """torch's CPU ops on one thread inside the block."""
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def threads_for(obs: Tensor, widest: int) -> contextlib.AbstractContextManager[None]:
    """One CPU thread for work up to `SMALL_WORK` per layer, else torch's setting."""
    samples = obs.numel() // obs.shape[-1]
    small = samples * widest**2 <= SMALL_WORK
    return _one_thread() if small and obs.device.type == "cpu" else contextlib.nullcontext()


def one_blas_thread() -> contextlib.AbstractContextManager[Any]:
    """The BLAS bundled with NumPy's wheel on one thread inside the block (torch's threads are
    left alone). The env loops around `NumpyActor` hold it: at paper size NumPy's OpenBLAS
    otherwise runs acting on a second, spinning thread that doubles its CPU time for no gain
    in wall time. A NumPy linked to a shared system BLAS is left as it is."""
    controller = ThreadpoolController()
    bundled = [lib.filepath for lib in controller.lib_controllers
               if "numpy" in Path(lib.filepath).parent.name]
    return controller.select(filepath=bundled).limit(limits=1)


class NumpyActor:
    """The actor's forward for one sample per task in NumPy, on zero-copy views of its tensors.

    The trainer acts on T samples per env step. In torch that forward is mostly per-op
    dispatch, and the dispatch also evicts MuJoCo's working set from the core's caches: on
    the quick preset a torch act took 0.14 ms and made the env step after it 0.3 ms slower;
    this takes 0.04 ms and the step barely slows (``paco bench --case collect``). It computes
    what the network's `NetworkSpec.numpy_forward` and `Actor` compute. ``parts()`` returns the
    actor and W as they are now: the views share memory with them, so in-place optimiser
    steps show at once; they are rebuilt when a tensor is replaced (as growing Φ does) or
    moved, and each rebuild checks the copy against the torch actor (`matches_torch`).
    """

    def __init__(self, parts: Callable[[], tuple[Actor, Tensor]], spec: NetworkSpec,
                 obs_dim: int) -> None:
        self.parts = parts
        self.spec = spec
        self.obs_dim = obs_dim
        self._key: list[tuple[int, torch.Size]] = []
        self._views: list[np.ndarray] = []
        self._matches = False

    def _tensors(self) -> list[Tensor]:
        actor, w = self.parts()
        tensors = [w]
        for layer in self.spec.layers(actor.net):
            tensors += (layer.weight, layer.bias)
        return tensors

    def matches_torch(self) -> bool:
        """Whether this copy computes the actor's forward: its network has a NumPy forward and,
        on a fixed probe input, its mean and log-std agree with torch's. Checked again when
        the tensors are replaced; warns once each time a NumPy forward does not match."""
        tensors = self._tensors()
        key = [(t.data_ptr(), t.shape) for t in tensors]
        if key != self._key:
            self._key = key
            known = self.spec.numpy_forward is not None and tensors[0].is_cpu
            self._views = [t.detach().numpy() for t in tensors] if known else []
            self._matches = bool(self._views) and self._parity()
            if self._views and not self._matches:
                warnings.warn(f"paco.fastpath.NumpyActor does not compute this actor "
                              f"({type(self.parts()[0].net).__name__}); acting runs in torch",
                              stacklevel=2)
        return self._matches

    def _parity(self) -> bool:
        """Compare with the torch actor on a probe made without any random draw."""
        actor, w = self.parts()
        tasks, obs_dim = w.shape[0], self.obs_dim
        probe = np.linspace(-1, 1, tasks * obs_dim, dtype=np.float32).reshape(tasks, obs_dim)
        try:
            mean, log_std = self._forward(probe)
            with torch.inference_mode():
                t_mean, t_log_std = actor(torch.from_numpy(probe)[:, None], w)
        except (ValueError, RuntimeError):  # shapes this copy cannot follow
            return False
        return (np.allclose(mean, t_mean[:, 0].numpy(), **PARITY_TOLERANCE)
                and np.allclose(log_std, t_log_std[:, 0].numpy(), **PARITY_TOLERANCE))

    def mean_and_log_std(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The Gaussian's mean and log-std ``(T, A)`` for float32 observations ``(T, obs)``;
        an error where `matches_torch` is False."""
        if not self.matches_torch():
            raise RuntimeError("NumpyActor does not compute this actor; act with the torch one")
        return self._forward(obs)

    def _forward(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w, *params = self._views
        assert self.spec.numpy_forward is not None
        x = self.spec.numpy_forward(obs, w, list(zip(params[0::2], params[1::2], strict=True)))
        actor = self.parts()[0]
        a = actor.action_dim
        return x[:, :a], actor_log_std(x[:, a:], actor.std_transform, np.tanh)

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """tanh(mean + std · ε), ε ~ N(0, 1) from ``rng``: `Actor.sample`'s action."""
        mean, log_std = self.mean_and_log_std(obs)
        noise = rng.standard_normal(mean.shape, dtype=np.float32)
        return np.tanh(mean + np.exp(log_std) * noise)


class GraphedUpdate:
    """Opt-in: an update replayed from a captured CUDA graph, on static batch tensors.

    ``update(batch)`` is the agent's update (`MultiTaskSAC.update`) and ``optimizers`` the
    optimisers it steps. One replay launches the whole update (critics, actor, α, W, target,
    resets) at once, which is what a small-batch update on a GPU needs; the update has no host
    sync, so it can be captured. ``__call__(batch)`` copies the batch into the static tensors
    and replays; the returned statistics are static tensors too, overwritten by the next call.
    The optimisers are made ``capturable`` (step counts on the GPU), and capturing runs
    ``warmup`` real updates on the example batch first. No ``loss_scale``. With
    ``capture=False`` (any device) the same copy-in path calls the eager update, which is how
    the wrapper is tested without a GPU.
    """

    def __init__(self, update: Callable[[dict[str, Tensor]], dict[str, Tensor]],
                 optimizers: Iterable[torch.optim.Optimizer], example: dict[str, Tensor],
                 capture: bool = True, warmup: int = 3) -> None:
        self.update = update
        self.static = {k: v.clone() for k, v in example.items()}
        self.graph: torch.cuda.CUDAGraph | None = None
        if not capture:
            return
        for opt in optimizers:
            for group in opt.param_groups:
                group["capturable"] = True
            for state in opt.state.values():
                if "step" in state:
                    state["step"] = state["step"].to(example["obs"].device, torch.float32)
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(warmup):
                update(self.static)
        torch.cuda.current_stream().wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.out = update(self.static)

    def __call__(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        for k, v in batch.items():
            self.static[k].copy_(v)
        if self.graph is None:
            return self.update(self.static)
        self.graph.replay()
        return self.out
