# One new physics variant for benchmarks/advise_heldout.py --physics ... --new worn
# (docs/heldout.md, "What it found with the neighbours rating"): its ranges were written down before any run with it
# and it is never trained on. Worn, polished parts (low friction, some bounce) on a coarser
# engine setting (1/120 s, 15-30 solver iterations) with a parallel-finger release. Its
# friction overlaps slippery's range, its time step is coarse's, its solver iterations lie
# between coarse's (10-20) and the others' (50), its release is parallel's: the combination
# is in no variant of the family. The same as `worn` in benchmarks/physics_wide.yaml.
simulate:
  physics:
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
