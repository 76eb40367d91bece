# A design of the physics family for benchmarks/advise_heldout.py --physics (docs/heldout.md,
# "A wider family"): every physical factor that one variant targets also varies, more broadly,
# in every variant that does not target it, so that leaving one variant out leaves each
# factor's range inside the training trials. Materials: the union of grippy's and slippery's
# ranges (and the default's between); the engine: the default's time step and 50 solver
# iterations up to coarse's 1/120 s and 10. Variants keep what they target.
# `worn` is a new variant whose ranges were written down before any run of this design:
# polished parts (low friction, some bounce) on a coarse engine with a parallel-finger
# release; every factor lies inside the wide family's ranges, the combination is new. It was
# scored (never trained on: --new worn) with the six variants of the task folders, not with
# this design (benchmarks/physics_worn.yaml).
simulate:
  physics:
    # --- sphere_dropping
    grippy:
      sphere_dropping: &sphere_engine
        spread: {time_step: {uniform: [0.0041667, 0.0083333]}, solver_iterations: {uniform: [10, 50]}}
      cube_stacking: &cube_engine
        spread: {time_step: {uniform: [0.0041667, 0.0083333]}, solver_iterations: {uniform: [10, 50]}}
      cube_tower: *cube_engine
    slippery:
      sphere_dropping: *sphere_engine
      cube_stacking: *cube_engine
      cube_tower: *cube_engine
    parallel:
      sphere_dropping: &sphere_both
        spread:
          time_step: {uniform: [0.0041667, 0.0083333]}
          solver_iterations: {uniform: [10, 50]}
          friction: {uniform: [0.15, 0.9]}
          support_friction: {uniform: [0.15, 0.9]}
          restitution: {uniform: [0.7, 0.9]}
          support_restitution: {uniform: [0.05, 0.85]}
          rolling_friction: {uniform: [0.001, 0.004]}
      cube_stacking: &cube_both
        spread:
          time_step: {uniform: [0.0041667, 0.0083333]}
          solver_iterations: {uniform: [10, 50]}
          friction: {uniform: [0.15, 0.9]}
          support_friction: {uniform: [0.15, 0.9]}
          restitution: {uniform: [0.05, 0.85]}
          support_restitution: {uniform: [0.05, 0.85]}
      cube_tower: *cube_both
    suction:
      sphere_dropping: *sphere_both
      cube_stacking: *cube_both
      cube_tower: *cube_both
    imperfect:
      sphere_dropping: *sphere_both
      cube_stacking: *cube_both
      cube_tower: *cube_both
    coarse:
      sphere_dropping:
        spread:
          friction: {uniform: [0.15, 0.9]}
          support_friction: {uniform: [0.15, 0.9]}
          restitution: {uniform: [0.7, 0.9]}
          support_restitution: {uniform: [0.05, 0.85]}
          rolling_friction: {uniform: [0.001, 0.004]}
      cube_stacking: &cube_materials
        spread:
          friction: {uniform: [0.15, 0.9]}
          support_friction: {uniform: [0.15, 0.9]}
          restitution: {uniform: [0.05, 0.85]}
          support_restitution: {uniform: [0.05, 0.85]}
      cube_tower: *cube_materials
    worn:
      sphere_dropping:
        extends: default
        time_step: 0.0083333
        spread:
          solver_iterations: {uniform: [15, 30]}
          friction: {uniform: [0.2, 0.35]}
          support_friction: {uniform: [0.2, 0.35]}
          restitution: {uniform: [0.8, 0.9]}
          support_restitution: {uniform: [0.5, 0.7]}
          rolling_friction: {uniform: [0.001, 0.003]}
          body_mass: {uniform: [0.056, 0.060]}
          lateral_speed_std: {uniform: [0.01, 0.03]}
          spin_std: {uniform: [0.1, 0.4]}
          table_friction: {uniform: [0.5, 0.7]}
      cube_stacking: &cube_worn
        extends: default
        time_step: 0.0083333
        spread:
          solver_iterations: {uniform: [15, 30]}
          friction: {uniform: [0.2, 0.35]}
          support_friction: {uniform: [0.2, 0.35]}
          restitution: {uniform: [0.5, 0.7]}
          support_restitution: {uniform: [0.5, 0.7]}
          body_mass: {uniform: [0.024, 0.026]}
          support_mass: {uniform: [0.024, 0.026]}
          tilt_std_deg: {uniform: [3.0, 7.0]}
          yaw_std_deg: {uniform: [1.0, 3.0]}
          lateral_speed_std: {uniform: [0.01, 0.03]}
          spin_std: {uniform: [0.1, 0.4]}
          table_friction: {uniform: [0.5, 0.7]}
      cube_tower: *cube_worn
