# One top-level key per stage; dvc.yaml lists exactly the keys each stage reads.
# The tasks the pipeline runs: each is its folder pipeline/tasks/<task> and an entry here
# (dvc.yaml runs every per-task stage over this list; docs/tasks.md, Adding a task). real:
# the folder tabulate reads the task's real trials from, recordings/real/<task>; a task
# without real trials names its simulation folder, recordings/sim/<task> (read once: its
# table holds simulation alone). Its counts come from simulate.trials.<task> and
# learn.tasks.<task> (dvc.yaml tracks those per task).
tasks:
  cube_stacking: {real: recordings/real/cube_stacking}
  sphere_dropping: {real: recordings/real/sphere_dropping}
  cube_tower: {real: recordings/real/cube_tower}
# Real trials (docs/sheets.md), one stage each in dvc.yaml: the operator sheets ingested,
# recordings/real/<task>/<sheet>.csv (and bags/) -> <sheet>.mcap; the robots whose model is
# adapted with their sheet's trials (models/<task>@<robot>); the tasks sim2real scores
# against their real trials. A task without real trials is in none of them.
real:
  sheets:
    cube_stacking-tiago: {task: cube_stacking, robot: tiago, sheet: tiago-2026-11-30}
    cube_stacking-ur3: {task: cube_stacking, robot: ur3, sheet: ur3-2026-11-30}
    sphere_dropping-tiago: {task: sphere_dropping, robot: tiago, sheet: tiago-2026-11-30}
    cube_tower-tiago: {task: cube_tower, robot: tiago, sheet: tiago-2026-11-30}
  adapt:
    cube_stacking-tiago: {task: cube_stacking, robot: tiago, sheet: tiago-2026-11-30}
    cube_stacking-ur3: {task: cube_stacking, robot: ur3, sheet: ur3-2026-11-30}
    sphere_dropping-tiago: {task: sphere_dropping, robot: tiago, sheet: tiago-2026-11-30}
  tasks: [cube_stacking, sphere_dropping, cube_tower]
simulate:
  # Trials per task: a small default that runs the whole mission in minutes. The paper's
  # counts (20,000 cubes, 800,000 spheres) are the `paper` run in the README.
  trials: {cube_stacking: 10000, sphere_dropping: 20000, cube_tower: 10000}
  # Trial k draws all its randomness from SeedSequence(seed, spawn_key=(k,)).
  seed: 0
  # Physics profile: default | reality-gap (a stand-in for a real robot); or a physics variant
  # (grippy, slippery, parallel, suction, coarse, imperfect), family (their mixture, drawn per
  # trial), family-without-<variant> (docs/physics.md). The default, family, learns the models
  # on the mixture (docs/heldout.md); `default` is the paper's single profile (metrics/paper/).
  profile: family
  # Trials per MCAP file (the unit of resume and of parallel work), per task. A worker builds
  # each sphere container body once per chunk (~0.3 ms a body): the paper run's 800,000
  # spheres go in chunks of 10,000 (README, the paper run).
  chunk_size: {cube_stacking: 1000, sphere_dropping: 1000, cube_tower: 1000}
  # Worker processes (0 = all cores); process (local pool) | ray (RAY_ADDRESS, else local).
  workers: 0
  executor: process
  # Retries of a chunk whose worker process died (SIGKILL, a crash in the physics engine).
  retries: 2
  # Trajectories: sample rate (Hz); which trials keep one: all | failures | fraction | none;
  # the share kept of the trials the mode selects, per task (bounds 800k-trial runs).
  record_hz: 30.0
  trajectories: failures
  trajectory_fraction: {cube_stacking: 1.0, sphere_dropping: 0.02, cube_tower: 0.05}
  # Physics overrides, profile -> task -> {PhysicsProfile field: value}, e.g.
  # {default: {cube_stacking: {friction: 0.5}}}. A variant of the family (profile `family`,
  # docs/physics.md) takes `spread` too, and a new variant `extends` a profile or variant:
  #   suction: {cube_stacking: {spread: {drop_speed: {uniform: [0.1, 0.4]}}}}
  #   magnetic: {cube_stacking: {extends: default, weight: 1.0, friction: 0.8,
  #                              spread: {restitution: {normal: [0.2, 0.05]}}}}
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
    cube_tower: {cube_base: cube_base, cube_1: cube_1, cube_2: cube_2, cube_3: cube_3}
tabulate:
  # Rows buffered per Parquet row group: bounds memory whatever the number of trials.
  batch_rows: 65536
  # Simulate runs one task's table holds on purpose (a physics family), task -> [PROFILE/sSEED, ...];
  # a task not listed takes exactly one complete run.
  mix: {}
learn:
  # Per task; keys (all optional): bins, labels, algorithm (gs|pc), alpha, knowledge, orient, required,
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
    cube_tower:
      # Temporal tiers come from the spec's actions (docs/tower.md); null values of actions
      # that were not attempted are the state na, not missing.
      bins: {xOff_1: 7, xOff_2: 7, xOff_3: 7, towerX_1: 5, towerX_2: 5}
      labels: {xOff_1: x, xOff_2: x, xOff_3: x, towerX_1: t, towerX_2: t}
      alpha: 0.05
      estimator: mle
      cv: {folds: 10, seed: 1}
      missing: fail
explain:
  # Success threshold: a solution has P(outcome in X_goal | do(solution)) > epsilon.
  epsilon: 0.8
  # Per task, in place of epsilon. The tower's explanations at 0.8 fixed 75 % of the second
  # cube's failures when applied and re-simulated (a failed trial's own unmodelled noise is
  # worse than average, so a solution just above 0.8 is too thin); at 0.9, 98 % (docs/explain.md).
  task_epsilon: {cube_tower: 0.9}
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
    cube_tower: [xOff_1, xOff_2, xOff_3]
  # Search trees kept in the outputs: all | reviewable (real, or with a trajectory) | none.
  trees: reviewable
  # Explanation validity (docs/explain.md): per physics profile, up to per_action explained
  # failures of each failed action re-simulated with their change and the same random
  # numbers (default: the table's failed trials; another profile: `plans` fresh plans run in
  # it, physics the model never saw). per_action 0: not measured.
  validity: {per_action: 100, plans: 600, seed: 0, profiles: [default, reality-gap]}
advise:
  # The Advisor (whyfail predict, whyfail serve, the prevent stage): a plan is executed as it
  # is when P(success | plan, history) > epsilon; else the closest correction whose
  # outcome-parent cell has at least min_support training rows, each changed value placed
  # margin x (interval width) inside the solution's interval (0.5: the midpoint). Defaults
  # measured by benchmarks/advise_sweep.py (README, Results).
  # These values are pipeline.advise.AdviseSettings' defaults (the Python API's too).
  epsilon: 0.95
  min_support: 20
  margin: 0.5
  max_changes: 8
  max_nodes: 20000
  # What the lab can carry out, per task (docs/advise.md, Inventory): each variable's
  # reachable range [min, max] (SI units) and resolution (step), the categories it has, and
  # its objects (e.g. the containers: type, size, height). {}: no limit.
  #   sphere_dropping:
  #     variables: {xOff: {range: [-0.05, 0.05], step: 0.005}}
  #     objects: [{name: glass-8, contType: Glass, contSize: 0.08, contHeight: 0.11}]
  inventory: {}
  # What a plan is rated by: bound (the lower bound of P: the cell's Beta(s+1/2, n-s+1/2)
  # quantile, and the worst physics variant of the training trials shrunk by `shrink`
  # pseudo-trials towards the pooled share; docs/advise.md) | estimate (the paper's P).
  rating: bound
  quantile: 0.1
  shrink: 10.0
  # 1: a cell is rated by the worst bound of itself and its neighbouring intervals along each
  # actionable continuous variable (deep inside the region that succeeds); 0: the cell alone.
  neighbours: 1
  # No correction rated above epsilon within reach: the best rated one, if it beats the
  # plan's rating by fallback_gain (null: leave the plan), searched fallback_depth x deeper.
  fallback_gain: 0.05
  fallback_depth: 4
  # Per task, its own values of any of the settings above (epsilon, min_support, margin,
  # max_changes, max_nodes, rating, quantile, shrink, fallback_gain, fallback_depth), in
  # place of the common ones for that task alone, e.g. {cube_tower: {epsilon: 0.85}} (a
  # task whose best cells are rated below the common epsilon); a command-line flag wins.
  tasks: {}
prevent:
  # Episodes per task (plans drawn from the task's sampling ranges): about +-2 % on the
  # error reduction at the default model (README).
  episodes: {cube_stacking: 1000, sphere_dropping: 2000, cube_tower: 500}
  # Episode k: plan and release perturbation from SeedSequence(seed, spawn_key=(k,)); not
  # simulate.seed, so no episode repeats a training trial.
  seed: 1000
  # Physics the episodes run in; the model is the one learned in simulate.profile.
  profiles: [default, reality-gap]
  # Bootstrap of the error reduction's interval.
  resamples: 2000
  bootstrap_seed: 0
  level: 0.95
  # Corrections into cells with fewer training rows count as thin support.
  thin_support: 100
heldout:
  # `whyfail heldout` (not a DVC stage; docs/heldout.md): per physics variant of a family
  # table, episodes of plans scored with the model learned without it, their seed, and the
  # bootstrap of the error reduction's interval.
  episodes: 300
  seed: 2000
  resamples: 2000
  bootstrap_seed: 0
  level: 0.95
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
    cube_tower: [xOff_1, xOff_2, xOff_3]
  # Heatmap axes per task, and the variables with one CPT panel per interval (Fig. 6 and 9).
  axes: {cube_stacking: [xOff, yOff], sphere_dropping: [xOff, yOff], cube_tower: [xOff_1, xOff_2]}
  cpt_panels:
    cube_stacking: [dropOff]
    sphere_dropping: [contSize, contHeight]
    cube_tower: [xOff_3]
  # Simulated reference at the points: resimulate (fresh pybullet trials, held out by
  # construction) | table (the table's own sim trials in the point's intervals) | none.
  sim_reference: resimulate
  sim_trials_per_point: 40
  sim_profile: default
  # The model adapted to each robot (params `adapt`), scored on real trials it never saw:
  # leave one point out, split by iteration (the first split_trials trials of every point
  # adapt, the rest are scored) and the learning curve (curve_repeats seeded draws of the
  # points adapted on, for 1, 2, 4, ... and all but one point).
  adapted: true
  split_trials: 3
  curve_repeats: 10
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
  # --serve: the port of the web viewer and the recording (HTTP); seconds to wait for it to listen.
  web_port: 9090
  serve_timeout_s: 20.0
  # Most search-tree nodes drawn per trial (breadth-first, plus each solution's path); null: all.
  max_tree_nodes: 60
adapt:
  # The simulation model is the prior of each robot's model: only P(outcome | parents)
  # changes. Dirichlet prior strengths tried (trials per parent configuration; null = the
  # recalibrated simulation as is) and L2 penalties of the logistic recalibration tried
  # (null = none); chosen by cross-validation on the robot's trials (one-standard-error rule).
  ess_grid: [1, 3, 10, 30, 100, null]
  l2_grid: [0.3, 3, 30, null]
  # Used when the trials cover fewer than min_cv_points parent configurations.
  default_ess: 10
  default_l2: null
  min_cv_points: 3
  # A robot needs at least this many real trials.
  min_trials: 10
  # Significance level of the tests of the structure on the real trials (warnings only).
  alpha: 0.05
  # Loss of the choice of l2 (leave one configuration out): deviance | abs.
  cv_loss: deviance
suggest:
  # Real trials per suggested evaluation point (rows of the sheet).
  trials_per_point: 5
  # Grid a robot can reproduce, per continuous variable: step in SI units (metres); a
  # variable not listed uses default_step. Points lie on multiples of the step within the ranges.
  grid: {}
  default_step: 0.005
