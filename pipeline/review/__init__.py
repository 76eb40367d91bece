"""Review failures in the rerun viewer (`whyfail review`).

One recording holds every reviewed trial; its default blueprint has an index tab and a tab
per trial (the 3D replay with the fix as a ghost, the height and outcome over time, the
explanation, the search tree, the outcome's CPT). The modules, down the floors:

  content  the review's types; picking the trials and joining their rows, trajectories and
           explanation records; the values at the closest solution
  cpt      the outcome's CPT, its heat map and colour scale
  replay   the trials (and their fixes) re-simulated to rest in pybullet
  text     the words: explanation and index markdown, tab names, the ghost's label
  tree     the search tree laid out, labelled and coloured
  shapes   mesh normals and outlines
  log      the review logged to rerun with its blueprint (the one module importing rerun)
  viewer   the web viewer served from this process behind a Content-Security-Policy
  digest   a digest of an .rrd's content, the same for the same data

The view types a task's geometry returns (`BodyView`, `Shape`) live in pipeline.tasks.views.
"""
