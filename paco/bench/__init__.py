"""``paco bench``: what PaCo costs, against a plain MLP, Multi-Task SAC and raw env stepping.

Cases, each at ``paper`` size (MT10: 10 tasks × 128, hidden [400, 400, 400], K = 5),
``quick`` size (the ``quick`` preset: 3 tasks × 128, [128, 128], K = 3) or ``tiny`` (the
``smoke`` preset, for tests), one module each: `layer`, `update`, `collect`, `train` and
`trained` (each module's docstring says what its case times and what its ratios are).
`harness` runs the chosen cases (targets, table) for `paco.commands.bench`, and `common` holds
what the cases share (sizes, agents, batches, interleaved timing). This package re-exports
their public names.
"""

from paco.bench.collect import raw_vector_env
from paco.bench.common import (
    BLOCK_SECONDS,
    SIZES,
    interleaved,
    make_agent,
    paired_ratio,
    random_batch,
)
from paco.bench.harness import CASES, TARGETS, format_table, run_cases
from paco.bench.layer import per_sample_forward, plain_mlp
from paco.bench.train import TRAIN_RUNS, TRAIN_STEPS
from paco.bench.trained import (
    DEAD_UNIT_SHARE,
    age_like_training,
    subnormal_count,
    subnormals_kept,
)
from paco.bench.update import compile_networks

__all__ = [
    "BLOCK_SECONDS", "CASES", "DEAD_UNIT_SHARE", "SIZES", "TARGETS", "TRAIN_RUNS", "TRAIN_STEPS",
    "age_like_training", "compile_networks", "format_table", "interleaved", "make_agent",
    "paired_ratio", "per_sample_forward", "plain_mlp", "random_batch", "raw_vector_env",
    "run_cases", "subnormal_count", "subnormals_kept",
]
