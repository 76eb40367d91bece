# The whole mission. Each stage runs `stages/<verb>.py`, which is `whyfail <verb> --params params.yaml`;
# `params` lists exactly the keys a stage reads, so a change re-runs that stage and what follows.
# Every per-task stage is one `foreach` over params.yaml `tasks` (a task is its folder
# pipeline/tasks/<task> and an entry there, docs/tasks.md); each depends on its own task
# folder and the generic task code, never on another task's folder. The stages of real
# trials run over params.yaml `real`: its sheets (ingest), adapted robots (adapt) and tasks
# (sim2real); a task without real trials has none of them.
stages:
  simulate:
    foreach: ${tasks}
    do:
      cmd: python stages/simulate.py ${key} --out recordings/sim/${key}
      deps:
        - stages/simulate.py
        - pipeline/simulate
        - pipeline/cli/simulate.py
        - pipeline/sim
        - pipeline/recording/writer.py
        - pipeline/recording/chunked.py
        - pipeline/provenance.py
        - pipeline/cluster.py
        - pipeline/runs.py
        - pipeline/tasks/__init__.py
        - pipeline/tasks/views.py
        - pipeline/tasks/${key}
      params:
        - simulate.trials.${key}
        - simulate.seed
        - simulate.profile
        - simulate.chunk_size
        - simulate.record_hz
        - simulate.trajectories
        - simulate.trajectory_fraction
        - simulate.physics
        - simulate.ranges
      outs:
        - recordings/sim/${key}

  # One stage a sheet: recordings/real/<task>/<sheet>.csv (and the task's bags) -> <sheet>.mcap.
  ingest:
    foreach: ${real.sheets}
    do:
      cmd: python stages/ingest.py recordings/real/${item.task}/${item.sheet}.csv --out recordings/real/${item.task}/
      deps:
        - stages/ingest.py
        - pipeline/ingest.py
        - pipeline/rosbag.py
        - pipeline/cli/ingest.py
        - pipeline/recording/writer.py
        - recordings/real/${item.task}/${item.sheet}.csv
        - recordings/real/${item.task}/bags
      params:
        - ingest
      outs:
        - recordings/real/${item.task}/${item.sheet}.mcap

  # A task's table: its simulation and `real` (its real trials' folder; a task without real
  # trials names its simulation folder again, read once: the table holds simulation alone).
  tabulate:
    foreach: ${tasks}
    do:
      cmd: python stages/tabulate.py recordings/sim/${key} ${item.real} --task ${key} --out data/${key}
      deps:
        - stages/tabulate.py
        - pipeline/tables.py
        - pipeline/cli/tabulate.py
        - pipeline/recording/reader.py
        - pipeline/runs.py
        - pipeline/schema.py
        - recordings/sim/${key}
        - ${item.real}
      params:
        - tabulate
      outs:
        - data/${key}/trials.parquet
        - data/${key}/trajectories.parquet

  learn:
    foreach: ${tasks}
    do:
      cmd: python stages/learn.py data/${key}/trials.parquet --task ${key} --out models/${key} --metrics metrics/learn_${key}.json
      deps:
        - stages/learn.py
        - pipeline/causal
        - pipeline/cli/learn.py
        - pipeline/tasks/${key}/task.yaml
        - data/${key}/trials.parquet
      params:
        - learn.tasks.${key}
      outs:
        - models/${key}
      metrics:
        - metrics/learn_${key}.json:
            cache: false

  explain:
    foreach: ${tasks}
    do:
      cmd: python stages/explain.py ${key} --metrics metrics
      deps:
        - stages/explain.py
        - pipeline/explain
        - pipeline/cli/explain.py
        - pipeline/tasks/__init__.py
        - pipeline/tasks/views.py
        - pipeline/tasks/${key}
        - pipeline/sim
        - models/${key}
        - data/${key}/trials.parquet
      params:
        - explain
      outs:
        - explanations/${key}.parquet
        - explanations/${key}.jsonl
      metrics:
        - metrics/explain_${key}.json:
            cache: false

  prevent:
    foreach: ${tasks}
    do:
      cmd: python stages/prevent.py ${key} --out metrics/prevention_${key}.json
      deps:
        - stages/prevent.py
        - pipeline/prevent.py
        - pipeline/advise.py
        - pipeline/cli/prevent.py
        - pipeline/cli/predict.py
        - pipeline/explain
        - pipeline/sim
        - pipeline/tasks/__init__.py
        - pipeline/tasks/views.py
        - pipeline/tasks/${key}
        - models/${key}
      params:
        - prevent
        - advise
      metrics:
        - metrics/prevention_${key}.json:
            cache: false

  # The tasks with real trials: the model against them, and the model adapted to each robot
  # scored on the trials it never saw.
  sim2real:
    foreach: ${real.tasks}
    do:
      cmd: >-
        python stages/sim2real.py models/${item} data/${item}/trials.parquet
        --out metrics --json metrics/sim2real_${item}.json --plots plots
      deps:
        - stages/sim2real.py
        - pipeline/sim2real.py
        - pipeline/adapted.py
        - pipeline/sim2real_actions.py
        - pipeline/explain/actions.py
        - pipeline/plots.py
        - pipeline/cli/sim2real.py
        - pipeline/adapt.py
        - pipeline/cli/adapt.py
        - pipeline/sim
        - pipeline/tasks/__init__.py
        - pipeline/tasks/views.py
        - pipeline/tasks/${item}
        - models/${item}
        - data/${item}/trials.parquet
      params:
        - sim2real
        - adapt
      outs:
        - metrics/sim2real_${item}.csv:
            cache: false
        - metrics/adapt_curve_${item}.csv:
            cache: false
      metrics:
        - metrics/sim2real_${item}.json:
            cache: false
      plots:
        - plots/cpt_${item}.png:
            cache: false
        - plots/dag_${item}.png:
            cache: false
        - plots/adapt_curve_${item}.png:
            cache: false
      # (plots/sim2real_<task>_<robot>.png, one a robot, are written beside these, not declared:
      # a stage's outputs cannot vary in number per item.)

  # One model per task and robot: the simulation model adapted with that robot's real trials
  # (its ingested recording holds only its trials).
  adapt:
    foreach: ${real.adapt}
    do:
      cmd: >-
        python stages/adapt.py models/${item.task} recordings/real/${item.task}/${item.sheet}.mcap
        --robot ${item.robot} --out models/${item.task}@${item.robot}
      deps:
        - stages/adapt.py
        - pipeline/adapt.py
        - pipeline/cli/adapt.py
        - models/${item.task}
        - recordings/real/${item.task}/${item.sheet}.mcap
      params:
        - adapt
      outs:
        - models/${item.task}@${item.robot}

  review:
    foreach: ${tasks}
    do:
      # rerun stamps fresh ids into every .rrd, so DVC tracks its content digest (the same
      # for the same data) and the .rrd beside it is the viewer's file, git-ignored.
      cmd: python stages/review.py models/${key} --save review/${key}.rrd && python -m pipeline.review.digest review/${key}.rrd
      deps:
        - stages/review.py
        - pipeline/review
        - pipeline/cli/review.py
        - pipeline/tasks/__init__.py
        - pipeline/tasks/views.py
        - pipeline/tasks/${key}
        - models/${key}
        - data/${key}/trials.parquet
        - data/${key}/trajectories.parquet
        - explanations/${key}.parquet
      params:
        - review.failures
        - review.sources
        - review.rate_hz
        - review.replay_hz
        - review.max_tree_nodes
      outs:
        - review/${key}.rrd.digest.json
