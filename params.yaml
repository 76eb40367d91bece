# One top-level key per stage; dvc.yaml lists exactly the keys each stage reads.
simulate:
  # Trials per task: a small default that runs the whole mission in minutes. The paper's
  # counts (20,000 cubes, 800,000 spheres) are the `paper` run in the README.
  trials: {cube_stacking: 10000, sphere_dropping: 20000}
  # Trial k draws all its randomness from SeedSequence(seed, spawn_key=(k,)).
  seed: 0
  # Physics profile: default | reality-gap (a stand-in for a real robot).
  profile: default
  # Trials per MCAP file (the unit of resume and of parallel work).
  chunk_size: 1000
  # Worker processes (0 = all cores); process (local pool) | ray (RAY_ADDRESS, else local).
  workers: 0
  executor: process
  # Trajectories: sample rate (Hz); which trials keep one: all | failures | fraction | none;
  # the share kept of the trials the mode selects, per task (bounds 800k-trial runs).
  record_hz: 30.0
  trajectories: failures
  trajectory_fraction: {cube_stacking: 1.0, sphere_dropping: 0.02}
  # Physics overrides, profile -> task -> {PhysicsProfile field: value}, e.g.
  # {default: {cube_stacking: {friction: 0.5}}}.
  physics: {}
  # Sampling-range overrides, task -> {variable: [min, max]} in SI units.
  ranges: {}
ingest:
  # TF frame of the world in the robots' ROS 2 bags.
  world_frame: world
  # Per task: body -> TF frame id in the bags.
  frames:
    cube_stacking: {cube_down: cube_down, cube_up: cube_up}
    sphere_dropping: {sphere: sphere, container: container}
tabulate:
  # Rows buffered per Parquet row group: bounds memory whatever the number of trials.
  batch_rows: 65536
learn:
  # Per task; keys (all optional): bins, labels, algorithm (gs|pc), alpha, orient, required,
  # forbidden, estimator (mle|bdeu), ess, cv {folds, seed}, missing (fail|drop), batch_size.
  tasks:
    cube_stacking:
      bins: {xOff: 5, yOff: 5, dropOff: 7}
      labels: {xOff: x, yOff: y, dropOff: z}
      alpha: 0.05
      estimator: mle
      cv: {folds: 10, seed: 1}
      missing: fail
    sphere_dropping:
      bins: {xOff: 5, yOff: 5, contSize: 5, contHeight: 5}
      labels: {xOff: x, yOff: y, contSize: s, contHeight: h}
      alpha: 0.05
      # The paper directed these by hand; contSize - contHeight share the unmodelled cause
      # scalingFactor, and the data cannot orient that edge.
      orient: [[contType, contHeight], [contType, contSize], [contType, contCurvature], [contSize, contHeight]]
      estimator: mle
      cv: {folds: 10, seed: 1}
      missing: fail
explain:
  # Success threshold: a solution has P(outcome in X_goal | do(solution)) > epsilon.
  epsilon: 0.8
  # A solution's outcome-parent configuration needs at least this many training rows.
  min_support: 20
  # Search limit: single-interval steps from the failure, nodes generated.
  max_changes: 8
  max_nodes: 20000
  # Variables tried first (BFS order among minimal solutions), per task; these orders
  # reproduce the choices of the paper's Table I.
  priority:
    cube_stacking: [dropOff, xOff, yOff, colorUp, colorDown]
    sphere_dropping: [contSize, contHeight, xOff, yOff, contType, contColor]
  # Search trees kept in the outputs: all | reviewable (real, or with a trajectory) | none.
  trees: reviewable
  closed_loop:
    # Failed sim trials re-simulated per task with the solution applied (0: off).
    sample_size: 300
    seed: 5
    # Also re-simulate the solutions of a stricter search at this epsilon (null: off).
    epsilon: 0.9
sim2real:
  # Bootstrap resamples behind every interval, their seed (also of the re-simulated
  # reference trials) and the interval level.
  resamples: 2000
  seed: 0
  level: 0.95
  # Variables whose values identify an evaluation point (the colours vary per trial).
  point_variables:
    cube_stacking: [xOff, yOff, dropOff]
    sphere_dropping: [contType, contSize, contHeight, xOff, yOff]
  # Heatmap axes, and the variables with one CPT panel per interval (Fig. 6 and 9).
  axes: [xOff, yOff]
  cpt_panels:
    cube_stacking: [dropOff]
    sphere_dropping: [contSize, contHeight]
  # Simulated reference at the points: resimulate (fresh pybullet trials, held out by
  # construction) | table (the table's own sim trials in the point's intervals) | none.
  sim_reference: resimulate
  sim_trials_per_point: 40
  sim_profile: default
review:
  # Failures reviewed (explanations' order) when neither --trial nor --failures is given.
  failures: 20
  # Sources of the failures reviewed: sim and/or real.
  sources: [sim, real]
  # Trajectory rate shown in the viewer (Hz); null keeps every recorded pose.
  rate_hz: null
  # Simulated trials re-simulated to rest at this rate (Hz), the fix as a ghost trajectory;
  # null: the recorded trajectory.
  replay_hz: 240
  # --serve: web viewer (HTTP) and gRPC ports; seconds to wait for them to listen.
  web_port: 9090
  grpc_port: 9876
  serve_timeout_s: 20.0
  # Most search-tree nodes drawn per trial (breadth-first, plus each solution's path); null: all.
  max_tree_nodes: 60
