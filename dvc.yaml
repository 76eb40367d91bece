# The whole mission. Each stage runs `stages/<verb>.py`, which is `whyfail <verb> --params params.yaml`;
# `params` lists exactly the keys a stage reads, so a change re-runs that stage and what follows.
stages:
  simulate:
    foreach: [cube_stacking, sphere_dropping, cube_tower]
    do:
      cmd: python stages/simulate.py ${item} --out recordings/sim/${item}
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
        - pipeline/tasks
      params:
        - simulate.trials.${item}
        - simulate.seed
        - simulate.profile
        - simulate.chunk_size
        - simulate.record_hz
        - simulate.trajectories
        - simulate.trajectory_fraction
        - simulate.physics
        - simulate.ranges
      outs:
        - recordings/sim/${item}

  ingest:
    cmd: >-
      python stages/ingest.py recordings/real/cube_stacking/tiago-2026-11-30.csv recordings/real/cube_stacking/ur3-2026-11-30.csv
      --out recordings/real/cube_stacking/ &&
      python stages/ingest.py recordings/real/sphere_dropping/tiago-2026-11-30.csv --out recordings/real/sphere_dropping/ &&
      python stages/ingest.py recordings/real/cube_tower/tiago-2026-11-30.csv --out recordings/real/cube_tower/
    deps:
      - stages/ingest.py
      - pipeline/ingest.py
      - pipeline/rosbag.py
      - pipeline/cli/ingest.py
      - pipeline/recording/writer.py
      - recordings/real/cube_stacking/tiago-2026-11-30.csv
      - recordings/real/cube_stacking/ur3-2026-11-30.csv
      - recordings/real/cube_stacking/bags
      - recordings/real/sphere_dropping/tiago-2026-11-30.csv
      - recordings/real/sphere_dropping/bags
      - recordings/real/cube_tower/tiago-2026-11-30.csv
      - recordings/real/cube_tower/bags
    params:
      - ingest
    outs:
      - recordings/real/cube_stacking/tiago-2026-11-30.mcap
      - recordings/real/cube_stacking/ur3-2026-11-30.mcap
      - recordings/real/sphere_dropping/tiago-2026-11-30.mcap
      - recordings/real/cube_tower/tiago-2026-11-30.mcap

  tabulate:
    foreach: [cube_stacking, sphere_dropping, cube_tower]
    do:
      cmd: python stages/tabulate.py recordings/sim/${item} recordings/real/${item} --task ${item} --out data/${item}
      deps:
        - stages/tabulate.py
        - pipeline/tables.py
        - pipeline/cli/tabulate.py
        - pipeline/recording/reader.py
        - pipeline/runs.py
        - pipeline/schema.py
        - recordings/sim/${item}
        - recordings/real/${item}
      params:
        - tabulate
      outs:
        - data/${item}/trials.parquet
        - data/${item}/trajectories.parquet

  learn:
    foreach: [cube_stacking, sphere_dropping, cube_tower]
    do:
      cmd: python stages/learn.py data/${item}/trials.parquet --task ${item} --out models/${item} --metrics metrics/learn_${item}.json
      deps:
        - stages/learn.py
        - pipeline/causal
        - pipeline/cli/learn.py
        - pipeline/tasks/${item}/task.yaml
        - data/${item}/trials.parquet
      params:
        - learn.tasks.${item}
      outs:
        - models/${item}
      metrics:
        - metrics/learn_${item}.json:
            cache: false

  explain:
    cmd: python stages/explain.py cube_stacking sphere_dropping cube_tower --metrics metrics
    deps:
      - stages/explain.py
      - pipeline/explain
      - pipeline/cli/explain.py
      - pipeline/tasks
      - pipeline/sim
      - models/cube_stacking
      - models/sphere_dropping
      - models/cube_tower
      - data/cube_stacking/trials.parquet
      - data/sphere_dropping/trials.parquet
      - data/cube_tower/trials.parquet
    params:
      - explain
    outs:
      - explanations/cube_stacking.parquet
      - explanations/cube_stacking.jsonl
      - explanations/sphere_dropping.parquet
      - explanations/sphere_dropping.jsonl
      - explanations/cube_tower.parquet
      - explanations/cube_tower.jsonl
    metrics:
      - metrics/explain_cube_stacking.json:
          cache: false
      - metrics/explain_sphere_dropping.json:
          cache: false
      - metrics/explain_cube_tower.json:
          cache: false

  prevent:
    cmd: python stages/prevent.py cube_stacking sphere_dropping cube_tower --out metrics/prevention.json
    deps:
      - stages/prevent.py
      - pipeline/prevent.py
      - pipeline/advise.py
      - pipeline/cli/prevent.py
      - pipeline/cli/predict.py
      - pipeline/explain
      - pipeline/sim
      - pipeline/tasks
      - models/cube_stacking
      - models/sphere_dropping
      - models/cube_tower
    params:
      - prevent
      - advise
    metrics:
      - metrics/prevention.json:
          cache: false

  sim2real:
    cmd: >-
      python stages/sim2real.py models/cube_stacking data/cube_stacking/trials.parquet
      models/sphere_dropping data/sphere_dropping/trials.parquet
      models/cube_tower data/cube_tower/trials.parquet --out metrics --plots plots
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
      - pipeline/tasks
      - models/cube_stacking
      - models/sphere_dropping
      - models/cube_tower
      - data/cube_stacking/trials.parquet
      - data/sphere_dropping/trials.parquet
      - data/cube_tower/trials.parquet
    params:
      - sim2real
      - adapt
    outs:
      - metrics/sim2real_cube_stacking.csv:
          cache: false
      - metrics/sim2real_sphere_dropping.csv:
          cache: false
      - metrics/adapt_curve_cube_stacking.csv:
          cache: false
      - metrics/adapt_curve_sphere_dropping.csv:
          cache: false
      - metrics/adapt_curve_cube_tower.csv:
          cache: false
      - metrics/sim2real_cube_tower.csv:
          cache: false
    metrics:
      - metrics/sim2real.json:
          cache: false
    plots:
      - plots/cpt_cube_stacking.png:
          cache: false
      - plots/cpt_sphere_dropping.png:
          cache: false
      - plots/sim2real_cube_stacking_tiago.png:
          cache: false
      - plots/sim2real_cube_stacking_ur3.png:
          cache: false
      - plots/sim2real_sphere_dropping_tiago.png:
          cache: false
      - plots/dag_cube_stacking.png:
          cache: false
      - plots/dag_sphere_dropping.png:
          cache: false
      - plots/adapt_curve_cube_stacking.png:
          cache: false
      - plots/adapt_curve_sphere_dropping.png:
          cache: false
      - plots/adapt_curve_cube_tower.png:
          cache: false
      - plots/cpt_cube_tower.png:
          cache: false
      - plots/sim2real_cube_tower_tiago.png:
          cache: false
      - plots/dag_cube_tower.png:
          cache: false

  # One model per task and robot: the simulation model adapted with that robot's real trials
  # (its ingested recording holds only its trials).
  adapt:
    foreach:
      cube_stacking-tiago: {task: cube_stacking, robot: tiago, sheet: tiago-2026-11-30}
      cube_stacking-ur3: {task: cube_stacking, robot: ur3, sheet: ur3-2026-11-30}
      sphere_dropping-tiago: {task: sphere_dropping, robot: tiago, sheet: tiago-2026-11-30}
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
    foreach: [cube_stacking, sphere_dropping, cube_tower]
    do:
      # rerun stamps fresh ids into every .rrd, so DVC tracks its content digest (the same
      # for the same data) and the .rrd beside it is the viewer's file, git-ignored.
      cmd: python stages/review.py models/${item} --save review/${item}.rrd && python -m pipeline.review.digest review/${item}.rrd
      deps:
        - stages/review.py
        - pipeline/review
        - pipeline/cli/review.py
        - pipeline/tasks
        - models/${item}
        - data/${item}/trials.parquet
        - data/${item}/trajectories.parquet
        - explanations/${item}.parquet
      params:
        - review.failures
        - review.sources
        - review.rate_hz
        - review.replay_hz
        - review.max_tree_nodes
      outs:
        - review/${item}.rrd.digest.json
