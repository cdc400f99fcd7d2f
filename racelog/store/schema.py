"""The data contract's tables: Arrow schemas of steps, episodes, metrics and exact, and how they are
buffered, coded and sent as MCAP messages (README, "Data contract")."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

EPISODE_OUTCOMES = ("timeout", "goal", "crash")  # code = outcome of the last move
_STR = pa.dictionary(pa.int32(), pa.string())
STEP_SCHEMA = pa.schema(
    [("run_id", _STR), ("phase", _STR), ("agent", _STR), ("setting", _STR)]
    + [("episode", pa.int32()), ("step", pa.int32())]
    + [(c, pa.int16()) for c in ("x", "y", "vx", "vy")]
    + [(c, pa.int8()) for c in ("action", "ax", "ay", "applied_ax", "applied_ay")]
    + [(c, pa.int16()) for c in ("next_x", "next_y", "next_vx", "next_vy")]
    + [("reward", pa.float32()), ("outcome", _STR), ("action_class", _STR)]
)
EPISODE_SCHEMA = pa.schema(
    [("run_id", _STR), ("phase", _STR), ("agent", _STR), ("setting", _STR)]
    + [(c, pa.int32()) for c in ("episode", "start_x", "start_y", "start_vx", "start_vy")]
    + [
        ("outcome", _STR),
        ("steps", pa.int32()),
        ("total_reward", pa.float64()),
        ("discounted_return", pa.float64()),
    ]
)
METRIC_SCHEMA = pa.schema(
    [
        ("run_id", _STR),
        ("agent", _STR),
        ("metric", _STR),
        ("index", pa.int64()),
        ("value", pa.float64()),
    ]
)

# One row per agent, setting and initial state: the exact figures of racelog.agents.exact.
EXACT_VALUES = (
    "p_goal", "p_crash", "p_timeout", "expected_steps", "expected_return",
    "expected_optimal", "expected_secure", "expected_fatal", "expected_goal_steps",
)  # fmt: skip
EXACT_SCHEMA = pa.schema(
    [("run_id", _STR), ("agent", _STR), ("setting", _STR)]
    + [(c, pa.int32()) for c in ("start_x", "start_y", "start_vx", "start_vy")]
    + [("weight", pa.float64())]
    + [(c, pa.float64()) for c in EXACT_VALUES]
)


def _required(schema: pa.Schema, nullable: tuple[str, ...] = ()) -> pa.Schema:
    """Columns never null are declared so: Parquet then skips their definition levels
    (measured 20% less Parquet encoding time for the step table)."""
    return pa.schema([f.with_nullable(f.name in nullable) for f in schema])


STEP_SCHEMA = _required(STEP_SCHEMA, nullable=("action_class",))
EPISODE_SCHEMA, METRIC_SCHEMA = _required(EPISODE_SCHEMA), _required(METRIC_SCHEMA)
EXACT_SCHEMA = _required(EXACT_SCHEMA)
TABLES = {
    "steps": STEP_SCHEMA,
    "metrics": METRIC_SCHEMA,
    "episodes": EPISODE_SCHEMA,
    "exact": EXACT_SCHEMA,
}
SORT_KEYS = {  # the order of a table's rows: in each part's runs, in a compacted file's row groups
    "steps": ("phase", "agent", "setting", "episode", "step"),
    "episodes": ("phase", "agent", "setting", "episode"),
    "metrics": ("agent", "metric", "index"),
    "exact": ("agent", "setting", "start_x", "start_y", "start_vx", "start_vy"),
}
CONSTANTS = {  # string columns given once per batch of rows
    "steps": ("run_id", "phase", "agent", "setting"),
    "episodes": ("run_id", "phase", "agent", "setting"),
    "metrics": ("run_id", "agent", "metric"),
    "exact": ("run_id", "agent", "setting"),
}
# Columns buffered per row; steps also take the applied action index (see Recorder.moves).
BUFFERED = {
    t: [f.name for f in schema if f.name not in CONSTANTS[t]]
    + (["applied_action"] if t == "steps" else [])
    for t, schema in TABLES.items()
}
MCAP_MESSAGE = {
    "steps": "StepBatch",
    "episodes": "EpisodeBatch",
    "metrics": "MetricBatch",
    "exact": "ExactBatch",
}
CODED = {"outcome", "action_class"}  # int code columns stored as strings in Parquet
MAX_MESSAGE_ROWS = 65_536
# Row-group min/max only where they let DuckDB skip a part or row group: a run, a phase
# (training or evaluation rows), an episode, a metric. The rest cost a quarter of the
# Parquet write (docs/benchmarks.md); agent and setting are left out (a part holds several
# settings, so their ranges skip little).
STATISTICS = ["run_id", "phase", "episode", "metric"]


def stored_dtype(schema: pa.Schema, name: str) -> np.dtype:
    """The numpy dtype a buffered column is stored with (int8 codes for coded strings
    and for the applied action index that ``Recorder.moves`` buffers)."""
    if name in CODED or name == "applied_action":
        return np.dtype(np.int8)
    return np.dtype(schema.field(name).type.to_pandas_dtype())


def empty_table(schema: pa.Schema) -> pa.Table:
    """A table of no rows (``Schema.empty_table`` imports pandas, 0.4 s of a fresh process)."""
    return pa.Table.from_batches([], schema)
