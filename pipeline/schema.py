"""Every on-disk name in one place: MCAP topics and schemas, Parquet columns, file layouts,
rerun entity paths. Stages and modules import these; nothing else spells them out."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pyarrow is imported on first use: `whyfail STAGE --help` needs none of it
    import pyarrow as pa

    from pipeline.tasks import TaskSpec

# --- MCAP -----------------------------------------------------------------------------
# One JSON message per trial: its setup, measured variables and outcome.
TRIAL_TOPIC = "/whyfail/trial"
TRIAL_SCHEMA_NAME = "whyfail.Trial"
# Trajectories of the moving bodies, Foxglove's well-known FrameTransforms (JSON encoding):
# one message per trial (at its start) holding one transform per body and sample time, each
# stamped with its sample time, parent frame WORLD_FRAME. (Earlier files held one
# message per sample time; readers place every pose by its transform's timestamp, so both
# layouts read alike.)
TRAJECTORY_TOPIC = "/whyfail/tf"
TRAJECTORY_SCHEMA_NAME = "foxglove.FrameTransforms"
WORLD_FRAME = "world"
# MCAP metadata record names.
RUN_METADATA = "whyfail.run"  # params, package version, git commit, pybullet version
CHUNK_METADATA = "whyfail.chunk"  # chunk index and the trial ids it holds
# Trials in one file are laid end to end on the log-time axis, TRIAL_GAP_NS apart; each trial's
# message carries its [t_start_ns, t_end_ns] and its trajectory message carries the trial's
# index in the file as its MCAP `sequence`: that is the trial boundary.
TRIAL_GAP_NS = 1_000_000_000

CHUNK_GLOB = "chunk-*.mcap"
# Values of the simulate params `trajectories` (recorded in each chunk's params metadata) and
# `executor`; here so that `whyfail simulate --help` lists them without importing the stage.
TRAJECTORY_MODES = ("all", "failures", "fraction", "none")
EXECUTORS = ("process", "ray")


def chunk_name(index: int) -> str:
    """File name of chunk `index` of a simulate run."""
    return f"chunk-{index:06d}.mcap"


# Fields of every trial message besides the task's variables and outcome.
TRIAL_FIELDS = {
    "trial_id": {"type": "string"},
    "task": {"type": "string"},
    "source": {"type": "string", "enum": ["sim", "real"]},
    "robot": {"type": ["string", "null"]},
    "operator": {"type": ["string", "null"]},
    "seed": {"type": ["integer", "null"]},
    "profile": {"type": ["string", "null"]},
    "timestamp": {"type": ["string", "null"]},
    "notes": {"type": ["string", "null"]},
    "steps": {"type": ["integer", "null"]},
    "sim_seconds": {"type": ["number", "null"]},
    "capped": {"type": ["boolean", "null"]},
    "has_trajectory": {"type": "boolean"},
    "t_start_ns": {"type": "integer"},
    "t_end_ns": {"type": "integer"},
}


# A family run's trials record their physics draw (pipeline.sim.physics.Family.recorded):
# the variant's name and the value simulated of every field the family spreads, as
# PHYSICS_VARIANT and PHYSICS_PREFIX + field, in the trial message and the trials table. They
# are not model variables.
PHYSICS_VARIANT = "physics_variant"
PHYSICS_PREFIX = "physics_"


def is_physics_column(name: str) -> bool:
    """Whether a trials-table column holds a trial's physics draw (not a model variable)."""
    return name.startswith(PHYSICS_PREFIX)


def physics_columns(fields) -> list[str]:
    """The trials table's physics columns of a family that spreads `fields` (none if none)."""
    fields = sorted(fields)
    return [PHYSICS_VARIANT, *(PHYSICS_PREFIX + f for f in fields)] if fields else []


def trial_json_schema(spec: TaskSpec, physics_fields=()) -> dict:
    """JSON schema of the trial channel of task `spec` (values may be null when not recorded);
    `physics_fields`: the fields a family run records per trial (physics_columns)."""
    props = dict(TRIAL_FIELDS)
    for v in spec.variables:
        if v.is_continuous:
            props[v.name] = {"type": ["number", "null"], "description": f"unit: {v.unit}"}
        else:
            props[v.name] = {"type": ["string", "null"], "enum": [*v.categories, None]}
    props[spec.outcome.name] = {"type": "boolean"}
    for c in physics_columns(physics_fields):
        props[c] = {"type": "string"} if c == PHYSICS_VARIANT else {"type": "number", "description": "physics draw"}
    return {
        "title": f"{TRIAL_SCHEMA_NAME} ({spec.name})",
        "type": "object",
        "properties": props,
        "required": ["trial_id", "task", "source", spec.outcome.name],
    }


# Foxglove FrameTransforms JSON schema (from @foxglove/schemas, jsonschema/FrameTransforms.json).
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
FRAME_TRANSFORMS_JSON_SCHEMA = {
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {
        "transforms": {
            "type": "array",
            "items": {
                "title": "foxglove.FrameTransform",
                "type": "object",
                "properties": {
                    "timestamp": _TIME,
                    "parent_frame_id": {"type": "string"},
                    "child_frame_id": {"type": "string"},
                    "translation": _VEC3,
                    "rotation": _QUAT,
                },
            },
        }
    },
}

# --- Parquet ----------------------------------------------------------------------------
TRIALS_FILE = "trials.parquet"
# trials.parquet's column naming each row's run (pipeline.runs): a simulate run's fingerprint,
# or the SHA-256 of a real trial's operator sheet (16 hex digits each).
RUN_COLUMN = "run"
# Schema metadata key of a table made from incomplete runs (tabulate --partial): JSON, each
# incomplete run's name -> its fingerprint, planned trials and chunks, missing chunk indexes.
PARTIAL_METADATA = "whyfail.partial"
# A model folder (models/<task>/): its format version and network files. XMLBIF under the
# suffix pyAgrum knows; BIF for bnlearn's read.bif (and pgmpy, pyAgrum).
MODEL_FORMAT_VERSION = 2  # 2: network.bifxml + network.bif (1: network.xmlbif)
NETWORK_FILE = "network.bifxml"
BIF_FILE = "network.bif"
TRAJECTORIES_FILE = "trajectories.parquet"
SALVAGE_REPORT_FILE = "salvage.json"  # what tabulate --salvage lost, beside the tables

# TRIAL_BASE_COLUMNS, RECORDING_COLUMN and TRAJECTORIES_SCHEMA are Arrow types, built on
# first access (module __getattr__) so that importing this module does not import pyarrow.
_ARROW_NAMES = ("TRIAL_BASE_COLUMNS", "RECORDING_COLUMN", "TRAJECTORIES_SCHEMA")


def _arrow_names() -> dict:
    import pyarrow as pa

    # Columns of trials.parquet before the task's variables; then each variable (continuous:
    # float64 metres; categorical/ordinal: dictionary-encoded string), then the outcome (bool),
    # then RECORDING_COLUMN.
    TRIAL_BASE_COLUMNS = [
        ("trial_id", pa.string()),
        ("task", pa.string()),
        ("source", pa.string()),
        ("robot", pa.string()),
        ("operator", pa.string()),
        ("seed", pa.int64()),
        ("profile", pa.string()),
        (RUN_COLUMN, pa.string()),
        ("timestamp", pa.string()),
        ("notes", pa.string()),
        ("steps", pa.int64()),
        ("sim_seconds", pa.float64()),
        ("capped", pa.bool_()),
        ("has_trajectory", pa.bool_()),
    ]
    RECORDING_COLUMN = ("recording", pa.string())

    TRAJECTORIES_SCHEMA = pa.schema(
        [
            ("trial_id", pa.string()),
            ("t", pa.float64()),  # seconds since the trial's release
            ("body", pa.dictionary(pa.int32(), pa.string())),
            ("x", pa.float64()),  # metres, world frame
            ("y", pa.float64()),
            ("z", pa.float64()),
            ("qx", pa.float64()),  # orientation quaternion, world frame
            ("qy", pa.float64()),
            ("qz", pa.float64()),
            ("qw", pa.float64()),
        ]
    )
    return {"TRIAL_BASE_COLUMNS": TRIAL_BASE_COLUMNS, "RECORDING_COLUMN": RECORDING_COLUMN,
            "TRAJECTORIES_SCHEMA": TRAJECTORIES_SCHEMA}


def __getattr__(name: str):
    if name in _ARROW_NAMES:
        if name not in globals():
            globals().update(_arrow_names())
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def trials_schema(spec: TaskSpec, physics_fields=()) -> pa.Schema:
    """Arrow schema of trials.parquet for task `spec`; a table of family runs has their
    physics columns (`physics_columns(physics_fields)`) after the outcome."""
    import pyarrow as pa

    fields = [pa.field(n, t) for n, t in __getattr__("TRIAL_BASE_COLUMNS")]
    for v in spec.variables:
        t = pa.float64() if v.is_continuous else pa.dictionary(pa.int32(), pa.string())
        fields.append(pa.field(v.name, t, metadata={"unit": v.unit, "kind": v.kind}))
    fields.append(pa.field(spec.outcome.name, pa.bool_()))
    for c in physics_columns(physics_fields):
        fields.append(pa.field(c, pa.dictionary(pa.int32(), pa.string()) if c == PHYSICS_VARIANT else pa.float64()))
    fields.append(pa.field(*__getattr__("RECORDING_COLUMN")))
    return pa.schema(fields, metadata={"task": spec.name})


# --- rerun ------------------------------------------------------------------------------
RERUN_APP_ID = "whyfail"
RERUN_TIMELINE = "sim_time"
RERUN_WORLD = "world"
RERUN_TRIALS = "trials"  # trials/<trial_id>/...


def read_model_json(path):
    """One JSON file of a model folder; a ModelError naming it if it is missing or not JSON."""
    import json

    from pipeline.errors import ModelError

    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelError(f"{path}: missing from the model folder") from None
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}: not valid JSON: {e}") from None
