# Sphere dropping (paper section IV-B). Lengths in metres. Frame: +x is the robot's right,
# +y is away from the robot, +z is up; offsets are the sphere's centre relative to the
# container's axis at release, 0.4 m above the table.
name: sphere_dropping
description: Drop a sphere from 0.4 m into a container (glass, plate or bowl).
scene: scene
# Defaults per stage (params.yaml overrides them).
defaults:
  simulate: {trials: 800000, trajectory_fraction: 0.02}
  explain: {priority: [contSize, contHeight, xOff, yOff, contType, contColor]}
  sim2real: {point_variables: [contType, contSize, contHeight, xOff, yOff], cpt_panels: [contSize, contHeight], axes: [xOff, yOff]}
  prevent: {episodes: 2000}
bodies: [sphere, container]
outcome:
  name: inCont
  goal: [true]
  success_words: the sphere came to rest inside the container
variables:
  - name: xOff
    kind: continuous
    unit: m
    sample: {uniform: [-0.06, 0.06]}
    randomized: true
    actionable: true
    bins: 5
    physical_range: [-0.3, 0.3]
    words: {subject: The sphere was dropped, up: too far to the right, down: too far to the left}
  - name: yOff
    kind: continuous
    unit: m
    sample: {uniform: [-0.06, 0.06]}
    randomized: true
    actionable: true
    bins: 5
    physical_range: [-0.3, 0.3]
    words: {subject: The sphere was dropped, up: too far to the front, down: too far to the back}
  - name: contType
    kind: categorical
    categories: [Glass, Plate, Bowl]
    sample: {choice: [Glass, Plate, Bowl]}
    randomized: true
    actionable: true
    words: {subject: The container was, names: {Glass: a glass, Plate: a plate, Bowl: a bowl}}
  # Not a model variable: it is the cause the experiment randomizes; the scene measures
  # contSize and contHeight from the container it scales.
  - name: scalingFactor
    kind: continuous
    unit: "1"
    sample: {uniform: [0.4, 1.0]}
    randomized: true
    actionable: false
    model: false
    physical_range: [0.05, 5.0]
  - name: contSize
    kind: continuous
    unit: m
    sample: {measured: diameter of the scaled container's rim}
    # Set through scalingFactor: the scene's inverse for the container type.
    knob: {variable: scalingFactor, selector: contType, inverse: scaling_for_size}
    actionable: true
    bins: 5
    physical_range: [0.01, 1.0]
    words: {subject: The container was, up: too big, down: too small}
  - name: contHeight
    kind: continuous
    unit: m
    sample: {measured: height of the scaled container}
    knob: {variable: scalingFactor, selector: contType, inverse: scaling_for_height}
    actionable: true
    bins: 5
    physical_range: [0.001, 1.0]
    words: {subject: The container was, up: too high, down: too low}
  - name: contCurvature
    kind: ordinal
    categories: [None, Low, High]
    sample: {measured: curvature class of the container's inner profile}
    actionable: false
    # Each container type has one inner profile, so one curvature class (ingest warns about
    # sheet rows that contradict it).
    determined_by: {contType: {Glass: None, Plate: Low, Bowl: High}}
    words: {subject: The container's curvature was, names: {None: none, Low: low, High: high}}
  - name: contColor
    kind: categorical
    categories: [Red, Blue, Green, Orange]
    sample: {choice: [Red, Blue, Green, Orange]}
    randomized: true
    actionable: true
    words: {subject: The container was, names: {Red: red, Blue: blue, Green: green, Orange: orange}}
