# The three-cube tower (Diehl & Ramirez-Amaro, RAS 2023): a base cube on the table and three
# 5 cm cubes stacked in turn (actions 1, 2, 3), each released as in cube_stacking. Lengths in
# metres. Frame: +x is the robot's right, +y away from the robot ("front"), +z up.
# Action i's offsets are cube i's centre relative to the centre of the cube below *as it
# actually rests* after action i-1 (what a robot sees), in world x/y. After each action the
# scene measures where cube i came to rest (the top the next action inherits; also when it
# fell): towerX_i, towerY_i (relative to the base cube's centre) and tilt_i (from upright, rad).
# The causal model holds xOff_i, towerX_1, towerX_2, the per-action outcomes onTop_1, onTop_2
# and towerStands (true exactly when onTop_3 is a success, so onTop_3 is not a node): the
# learner's joint count table bounds a network's size, so yOff_i and dropOff_i are drawn from
# narrow ranges (they still act in the physics) and, like towerY_i and tilt_i, are recorded
# only. The structure is learned per action context (docs/tower.md).
# onTop_i: cube i rests on the cube below and everything below still stands; an action after a
# failed one is not attempted (its variables are null, onTop_i = not_attempted); the
# learner models such a null as the state `na` of the variable (docs/tower.md).
# Words: explain speaks of the past ("The third cube fell because the first cube was stacked
# too far to the right of the base cube."), the Advisor of the plan, from the `plan` words
# ("Place the first cube 1.2 cm further to the left: as planned, the first cube would fall.").
name: cube_tower
description: Stack three cubes on a base cube, one after the other.
scene: scene
# Defaults per stage (params.yaml overrides them).
defaults:
  simulate: {trials: 60000, trajectory_fraction: 0.05}
  # epsilon: the explanations' threshold (0.8 fixed 75 % of the second cube's failures when
  # re-simulated, 0.9 98 %: docs/explain.md, explanation validity).
  explain: {priority: [xOff_1, yOff_1, dropOff_1, xOff_2, yOff_2, dropOff_2, xOff_3, yOff_3, dropOff_3], epsilon: 0.9}
  prevent: {episodes: 1000}
  sim2real: {point_variables: [xOff_1, xOff_2, xOff_3], axes: [xOff_1, xOff_2], cpt_panels: [xOff_3]}
bodies: [cube_base, cube_1, cube_2, cube_3]
outcome:
  name: towerStands
  goal: [true]
  success_words: the tower of three cubes stood
actions:
  - {index: 1, outcome: onTop_1, words: the first cube}
  - {index: 2, outcome: onTop_2, words: the second cube}
  - {index: 3, outcome: onTop_3, words: the third cube}
variables:
  - name: xOff_1
    kind: continuous
    unit: m
    action: 1
    sample: {uniform: [-0.03, 0.03]}
    randomized: true
    actionable: true
    bins: 7
    physical_range: [-0.15, 0.15]
    words: {subject: The first cube was stacked, up: too far to the right, down: too far to the left, relation: of the base cube,
            plan: {subject: Place the first cube, up: further to the right, down: further to the left}}
  - name: yOff_1
    kind: continuous
    unit: m
    action: 1
    sample: {uniform: [-0.005, 0.005]}
    randomized: true
    actionable: true
    model: false
    physical_range: [-0.15, 0.15]
    words: {subject: The first cube was stacked, up: too far to the front, down: too far to the back, relation: of the base cube}
  - name: dropOff_1
    kind: continuous
    unit: m
    action: 1
    sample: {uniform: [0.004, 0.02]}
    randomized: true
    actionable: true
    model: false
    physical_range: [0.0, 0.3]
    words: {subject: The first cube was stacked, up: too high, down: too low}
  - name: onTop_1
    kind: categorical
    action: 1
    categories: [success, failure, not_attempted]
    sample: {measured: cube 1 at rest on cube 0 with everything below standing}
    words: {subject: The first cube, names: {success: stayed on top, failure: fell, not_attempted: was not stacked},
            plan: {subject: the first cube, names: {success: would stay on top, failure: would fall}}}
  - name: towerX_1
    kind: continuous
    unit: m
    action: 1
    sample: {measured: x of cube 1's resting centre relative to the base cube's}
    bins: 5
    physical_range: [-0.3, 0.3]
    words: {subject: The tower was, up: leaning to the right, down: leaning to the left}
  - name: towerY_1
    kind: continuous
    unit: m
    action: 1
    model: false
    sample: {measured: y of cube 1's resting centre relative to the base cube's}
    physical_range: [-0.3, 0.3]
    words: {subject: The tower was, up: leaning to the front, down: leaning to the back}
  - name: tilt_1
    kind: continuous
    unit: rad
    action: 1
    model: false
    sample: {measured: angle between cube 1's up axis and the vertical at rest}
    physical_range: [0.0, 3.1416]
  - name: xOff_2
    kind: continuous
    unit: m
    action: 2
    sample: {uniform: [-0.03, 0.03]}
    randomized: true
    actionable: true
    bins: 7
    physical_range: [-0.15, 0.15]
    words: {subject: The second cube was stacked, up: too far to the right, down: too far to the left, relation: of the first cube,
            plan: {subject: Place the second cube, up: further to the right, down: further to the left}}
  - name: yOff_2
    kind: continuous
    unit: m
    action: 2
    sample: {uniform: [-0.005, 0.005]}
    randomized: true
    actionable: true
    model: false
    physical_range: [-0.15, 0.15]
    words: {subject: The second cube was stacked, up: too far to the front, down: too far to the back, relation: of the first cube}
  - name: dropOff_2
    kind: continuous
    unit: m
    action: 2
    sample: {uniform: [0.004, 0.02]}
    randomized: true
    actionable: true
    model: false
    physical_range: [0.0, 0.3]
    words: {subject: The second cube was stacked, up: too high, down: too low}
  - name: onTop_2
    kind: categorical
    action: 2
    categories: [success, failure, not_attempted]
    sample: {measured: cube 2 at rest on cube 1 with everything below standing}
    words: {subject: The second cube, names: {success: stayed on top, failure: fell, not_attempted: was not stacked},
            plan: {subject: the second cube, names: {success: would stay on top, failure: would fall}}}
  - name: towerX_2
    kind: continuous
    unit: m
    action: 2
    sample: {measured: x of cube 2's resting centre relative to the base cube's}
    bins: 5
    physical_range: [-0.3, 0.3]
    words: {subject: The tower was, up: leaning to the right, down: leaning to the left}
  - name: towerY_2
    kind: continuous
    unit: m
    action: 2
    model: false
    sample: {measured: y of cube 2's resting centre relative to the base cube's}
    physical_range: [-0.3, 0.3]
    words: {subject: The tower was, up: leaning to the front, down: leaning to the back}
  - name: tilt_2
    kind: continuous
    unit: rad
    action: 2
    model: false
    sample: {measured: angle between cube 2's up axis and the vertical at rest}
    physical_range: [0.0, 3.1416]
  - name: xOff_3
    kind: continuous
    unit: m
    action: 3
    sample: {uniform: [-0.03, 0.03]}
    randomized: true
    actionable: true
    bins: 7
    physical_range: [-0.15, 0.15]
    words: {subject: The third cube was stacked, up: too far to the right, down: too far to the left, relation: of the second cube,
            plan: {subject: Place the third cube, up: further to the right, down: further to the left}}
  - name: yOff_3
    kind: continuous
    unit: m
    action: 3
    sample: {uniform: [-0.005, 0.005]}
    randomized: true
    actionable: true
    model: false
    physical_range: [-0.15, 0.15]
    words: {subject: The third cube was stacked, up: too far to the front, down: too far to the back, relation: of the second cube}
  - name: dropOff_3
    kind: continuous
    unit: m
    action: 3
    sample: {uniform: [0.004, 0.02]}
    randomized: true
    actionable: true
    model: false
    physical_range: [0.0, 0.3]
    words: {subject: The third cube was stacked, up: too high, down: too low}
  - name: onTop_3
    kind: categorical
    action: 3
    model: false
    categories: [success, failure, not_attempted]
    sample: {measured: cube 3 at rest on cube 2 with everything below standing}
    words: {subject: The third cube, names: {success: stayed on top, failure: fell, not_attempted: was not stacked},
            plan: {subject: the third cube, names: {success: would stay on top, failure: would fall}}}
  - name: tilt_3
    kind: continuous
    unit: rad
    action: 3
    model: false
    sample: {measured: angle between cube 3's up axis and the vertical at rest}
    physical_range: [0.0, 3.1416]
  - name: towerX_3
    kind: continuous
    unit: m
    action: 3
    model: false
    sample: {measured: x of cube 3's resting centre relative to the base cube's}
    physical_range: [-0.3, 0.3]
  - name: towerY_3
    kind: continuous
    unit: m
    action: 3
    model: false
    sample: {measured: y of cube 3's resting centre relative to the base cube's}
    physical_range: [-0.3, 0.3]
