# Cube stacking (paper section IV-A). Lengths in metres. Frame: +x is the robot's right,
# +y is away from the robot ("front"), +z is up; offsets are CubeUp's centre relative to
# CubeDown's centre at release.
name: cube_stacking
description: Stack CubeUp on top of CubeDown by releasing it above the lower cube.
scene: scene
# Defaults per stage (params.yaml overrides them).
defaults:
  simulate: {trials: 20000, trajectory_fraction: 1.0}
  explain: {priority: [dropOff, xOff, yOff, colorUp, colorDown]}
  sim2real: {point_variables: [xOff, yOff, dropOff], cpt_panels: [dropOff], axes: [xOff, yOff]}
  prevent: {episodes: 1000}
bodies: [cube_down, cube_up]
outcome:
  name: onTop
  goal: [true]
  success_words: the upper cube stayed on top of the lower cube
variables:
  - name: xOff
    kind: continuous
    unit: m
    sample: {uniform: [-0.03, 0.03]}
    randomized: true
    actionable: true
    bins: 5
    physical_range: [-0.15, 0.15]
    words: {subject: The upper cube was stacked, up: too far to the right, down: too far to the left, relation: of the lower cube}
  - name: yOff
    kind: continuous
    unit: m
    sample: {uniform: [-0.03, 0.03]}
    randomized: true
    actionable: true
    bins: 5
    physical_range: [-0.15, 0.15]
    words: {subject: The upper cube was stacked, up: too far to the front, down: too far to the back, relation: of the lower cube}
  - name: dropOff
    kind: continuous
    unit: m
    sample: {uniform: [0.004, 0.10]}
    randomized: true
    actionable: true
    bins: 7
    physical_range: [0.0, 0.3]
    words: {subject: The upper cube was stacked, up: too high, down: too low}
  - name: colorUp
    kind: categorical
    categories: [Red, Blue, Green, Orange]
    sample: {choice: [Red, Blue, Green, Orange]}
    randomized: true
    actionable: true
    words: {subject: The upper cube was, names: {Red: red, Blue: blue, Green: green, Orange: orange}}
  - name: colorDown
    kind: categorical
    categories: [Red, Blue, Green, Orange]
    sample: {choice: [Red, Blue, Green, Orange]}
    randomized: true
    actionable: true
    words: {subject: The lower cube was, names: {Red: red, Blue: blue, Green: green, Orange: orange}}
