# The whole mission. Each stage runs `stages/<verb>.py`, which is `whyfail <verb> --params params.yaml`;
# `params` lists exactly the keys a stage reads, so a change re-runs that stage and what follows.
stages:
  simulate:
    foreach: [cube_stacking, sphere_dropping]
    do:
      cmd: python stages/simulate.py ${item} --out recordings/sim/${item}
      deps:
        - stages/simulate.py
        - pipeline/simulate.py
        - pipeline/cli/simulate.py
        - pipeline/sim
        - pipeline/recording/writer.py
        - pipeline/tasks/${item}.yaml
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
      python stages/ingest.py recordings/real/cube_stacking/tiago.csv recordings/real/cube_stacking/ur3.csv
      --out recordings/real/cube_stacking/ &&
      python stages/ingest.py recordings/real/sphere_dropping/tiago.csv --out recordings/real/sphere_dropping/
    deps:
      - stages/ingest.py
      - pipeline/ingest.py
      - pipeline/rosbag.py
      - pipeline/cli/ingest.py
      - pipeline/recording/writer.py
      - recordings/real/cube_stacking/tiago.csv
      - recordings/real/cube_stacking/ur3.csv
      - recordings/real/cube_stacking/bags
      - recordings/real/sphere_dropping/tiago.csv
      - recordings/real/sphere_dropping/bags
    params:
      - ingest
    outs:
      - recordings/real/cube_stacking/tiago.mcap
      - recordings/real/cube_stacking/ur3.mcap
      - recordings/real/sphere_dropping/tiago.mcap

  tabulate:
    foreach: [cube_stacking, sphere_dropping]
    do:
      cmd: python stages/tabulate.py recordings/sim/${item} recordings/real/${item} --task ${item} --out data/${item}
      deps:
        - stages/tabulate.py
        - pipeline/tables.py
        - pipeline/cli/tabulate.py
        - pipeline/recording/reader.py
        - pipeline/schema.py
        - recordings/sim/${item}
        - recordings/real/${item}
      params:
        - tabulate
      outs:
        - data/${item}/trials.parquet
        - data/${item}/trajectories.parquet

  learn:
    foreach: [cube_stacking, sphere_dropping]
    do:
      cmd: python stages/learn.py data/${item}/trials.parquet --task ${item} --out models/${item} --metrics metrics/learn_${item}.json
      deps:
        - stages/learn.py
        - pipeline/causal
        - pipeline/cli/learn.py
        - data/${item}/trials.parquet
      params:
        - learn.tasks.${item}
      outs:
        - models/${item}
      metrics:
        - metrics/learn_${item}.json:
            cache: false

  explain:
    cmd: python stages/explain.py cube_stacking sphere_dropping
    deps:
      - stages/explain.py
      - pipeline/explain
      - pipeline/cli/explain.py
      - pipeline/sim
      - models/cube_stacking
      - models/sphere_dropping
      - data/cube_stacking/trials.parquet
      - data/sphere_dropping/trials.parquet
    params:
      - explain
    outs:
      - explanations/cube_stacking.parquet
      - explanations/cube_stacking.jsonl
      - explanations/sphere_dropping.parquet
      - explanations/sphere_dropping.jsonl
    metrics:
      - metrics/prevention.json:
          cache: false

  sim2real:
    cmd: >-
      python stages/sim2real.py models/cube_stacking data/cube_stacking/trials.parquet
      models/sphere_dropping data/sphere_dropping/trials.parquet --out metrics --plots plots
    deps:
      - stages/sim2real.py
      - pipeline/sim2real.py
      - pipeline/plots.py
      - pipeline/cli/sim2real.py
      - pipeline/sim
      - models/cube_stacking
      - models/sphere_dropping
      - data/cube_stacking/trials.parquet
      - data/sphere_dropping/trials.parquet
    params:
      - sim2real
    outs:
      - metrics/sim2real_cube_stacking.csv:
          cache: false
      - metrics/sim2real_sphere_dropping.csv:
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

  review:
    foreach: [cube_stacking, sphere_dropping]
    do:
      cmd: python stages/review.py models/${item} --save review/${item}.rrd
      deps:
        - stages/review.py
        - pipeline/review.py
        - pipeline/cli/review.py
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
        - review/${item}.rrd
