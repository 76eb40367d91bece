"""A review logged to rerun: the one module of the review that imports rerun.

One recording holds every reviewed trial, each under its own entity `trials/<trial_id>/`:

  world/table, world/axes, world/robot  the table top (z = 0) and labelled axis arrows (static)
  trials/<id>/world/<body>           the body's shape (static) and its pose over `sim_time`
                                     (seconds since release): the trial re-simulated to rest
                                     (`with_replays`), else the recorded trajectory, else the setup
  trials/<id>/world/ghost/<body>     the fix: translucent magenta bodies the closest solution
                                     moves, replaying the corrected re-simulation, labelled
                                     "fix: x3 y3, P = 0.86"; world/fix_arrow from the release
                                     pose to the corrected one
  trials/<id>/series/height/*        the moving body's height (cm): this trial, the fix, the
                                     moment it failed; series/outcome/*: the outcome over time
  trials/<id>/explanation            the explanation as markdown (sentence first)
  trials/<id>/tree/*                 the search tree drawn in 2D: edges, the path to the fix,
                                     nodes labelled with their configuration and P, a legend
  model/cpt                          P(outcome in X_goal | parents) as a tensor
  model/cpt_map/*                    its heat map (viridis) with axes and colour scale;
                                     cells/<id>: a trial's cell and its fix's
  model/legend, index                markdown: the CPT's axes; the list of reviewed trials

The default blueprint has an index tab and one tab per trial, each with views of its own.
Everything but the poses, the series and the event log is static; those are on two timelines,
`sim_time` and `since_failure` (sim_time minus the trial's moment of failure, so that the one
cursor at 0 shows every trial at its failure). Each trial's 3D view starts from a camera fitted
to its bodies (`pipeline.review.camera`).

Frame: world, metres, +x the robot's right, +y away from the robot, +z up; quaternions xyzw.
"""

from __future__ import annotations

import functools
from typing import Any, Mapping, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pipeline.review.camera import fitted_eye
from pipeline.review.content import Review, TrialReview, _each, action_bodies, corrected_actions, release_index, scene_bodies
from pipeline.review.cpt import CPT_CELL, OutcomeCPT, _cpt_grid, cpt_cell, cpt_heatmap, cpt_labels, cpt_legend, viridis
from pipeline.review.replay import action_events
from pipeline.review.series import FAILURE_TIMELINE, OUTCOME_RANGE, cursor_time, legend_corners, trial_series
from pipeline.review.shapes import _same_setup, mesh_wireframe, vertex_normals
from pipeline.review.text import _fmt_p, explanation_markdown, fix_label, index_markdown, tab_name, tree_note
from pipeline.review.tree import TREE_COLORS, TREE_LEGEND, TreeDrawing, tree_drawing, tree_table
from pipeline.schema import RERUN_APP_ID, RERUN_TIMELINE, RERUN_TRIALS, RERUN_WORLD
from pipeline.tasks import ACTION_SUCCESS, TaskSpec
from pipeline.tasks.views import NEUTRAL, Shape
from pipeline.trajectory import Trajectory

MODEL_ROOT = "model"
# Under a trial without a search tree: why there is none (markdown).
TREE_NOTE = "tree_note"
# The right column of a trial's tab: explanation, search tree, CPT (the tree and the CPT get the
# room their labels need; the explanation scrolls).
RIGHT_SHARES = (3, 4, 3)
INDEX_ENTITY = "index"

# The table top (metres) and its colour.
TABLE_HALF_SIZE = (0.3, 0.3, 0.001)
TABLE_COLOR = (205, 190, 160)


def log_tree(rec: rr.RecordingStream, root: str, drawing: TreeDrawing) -> None:
    """A tree drawing under `root` (a 2D space, y down): edges, the path, nodes, the legend."""
    pos = dict(zip(drawing.ids, drawing.positions))
    rec.log(
        f"{root}/edges",
        rr.LineStrips2D([[pos[a], pos[b]] for a, b in drawing.edges] or [[(0, 0), (0, 0)]],
                        colors=[(150, 150, 150)], radii=[1.2], draw_order=1.0),
        static=True,
    )
    steps = list(zip(drawing.path[:-1], drawing.path[1:]))
    if steps:
        rec.log(
            f"{root}/path",
            rr.LineStrips2D([[pos[a], pos[b]] for a, b in steps], colors=[TREE_COLORS["path"]], radii=[4.0], draw_order=2.0),
            static=True,
        )
    radius = {"failure": 11.0, "fix": 12.0, "path": 9.0, "solution": 9.0, "expanded": 7.0, "unsupported": 6.0}
    rec.log(
        f"{root}/nodes",
        rr.Points2D(
            drawing.positions,
            radii=[radius[k] for k in drawing.kinds],
            colors=[TREE_COLORS[k] for k in drawing.kinds],
            labels=drawing.labels,
            show_labels=True,
            draw_order=3.0,
        ),
        static=True,
    )
    rec.log(
        f"{root}/legend",
        rr.Points2D(
            drawing.legend_positions,
            radii=[7.0],
            colors=[TREE_COLORS[k] for k, _ in TREE_LEGEND],
            labels=[text for _, text in TREE_LEGEND],
            show_labels=True,
            draw_order=3.0,
        ),
        static=True,
    )


def log_cpt(rec: rr.RecordingStream, root: str, cpt: OutcomeCPT, cell: int = CPT_CELL) -> None:
    """The heat map with its axes (the parents' states), a colour scale and the grey
    'no data' swatch, under `root` (a 2D space, pixels, y down), labelled to be read in a
    trial tab's pane (`cpt_labels`)."""
    p2, _ = _cpt_grid(cpt)
    rows, cols = p2.shape
    img = cpt_heatmap(cpt, cell)
    rec.log(f"{root}/image", rr.Image(img), static=True)
    lab = cpt_labels(cpt, cell=cell)
    # Colour scale: a bar half a cell wide, 1 at the top, 0 at the bottom, then the grey swatch.
    h = max(rows, 3) * cell
    bar = viridis(np.linspace(1.0, 0.0, h))[:, None, :].repeat(cell // 2, axis=1)
    rec.log(f"{root}/scale", rr.Image(bar), rr.Transform3D(translation=(lab.scale_x, 0.0, 0.0)), static=True)
    (mx, my), (sx, sy) = lab.swatch
    rec.log(f"{root}/no_data", rr.Boxes2D(mins=[(mx, my)], sizes=[(sx, sy)], colors=[NEUTRAL]), static=True)
    rec.log(
        f"{root}/labels",
        rr.Points2D(lab.points, radii=[0.01], colors=[(90, 90, 90)], labels=lab.texts, show_labels=True),
        static=True,
    )


GHOST_COLOR = (204, 0, 204)  # magenta: unlike any body colour (red, blue, green, orange, table)
GHOST_SOLID_ALPHA = 150  # of the transparent fill's edges; the fill itself is see-through
CPT_ROOT = f"{MODEL_ROOT}/cpt_map"


def trial_root(trial_id: str) -> str:
    """Entity path of one trial: trials/<trial_id> (the id escaped as one path part)."""
    return f"{RERUN_TRIALS}/{rr.escape_entity_path_part(str(trial_id))}"


def _shape_archetype(shape: Shape, color: tuple[int, ...], ghost: bool = False, label: str | None = None):
    """The archetype drawing `shape`: solid and opaque, or for a ghost a translucent fill with
    its edges drawn (a mesh: its outline alone)."""
    if shape.kind == "mesh":
        if ghost:
            return rr.LineStrips3D(mesh_wireframe(shape.vertices), colors=[(*color[:3], 220)], radii=[0.0012],
                                   labels=[label] if label else None, show_labels=bool(label))
        return rr.Mesh3D(
            vertex_positions=shape.vertices,
            triangle_indices=shape.triangles,
            vertex_normals=vertex_normals(shape.vertices, shape.triangles),
            albedo_factor=(*color[:3], 255),
        )
    return _solid(shape.kind, tuple(shape.half_size), (*color[:3], GHOST_SOLID_ALPHA if ghost else 255), ghost, label)


@functools.lru_cache(maxsize=256)
def _solid(kind: str, half_size: tuple[float, float, float], rgba: tuple[int, int, int, int], ghost: bool, label: str | None = None):
    # Building an archetype costs ~1 ms; the few distinct boxes and spheres are made once.
    labels = [label] if label else None
    fill = "transparentfillmajorwireframe" if ghost else "solid"
    if kind == "box":
        return rr.Boxes3D(half_sizes=[half_size], colors=[rgba], fill_mode=fill, radii=[0.0009] if ghost else None,
                          labels=labels, show_labels=bool(label))
    return rr.Ellipsoids3D(half_sizes=[half_size], colors=[rgba], fill_mode=fill, line_radii=[0.0007] if ghost else None,
                           labels=labels, show_labels=bool(label))


def log_scene(rec: rr.RecordingStream) -> None:
    """The static world: axes convention, the table top and labelled axis arrows on it."""
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(
        f"{RERUN_WORLD}/table",
        rr.Boxes3D(
            half_sizes=[TABLE_HALF_SIZE],
            centers=[(0.0, 0.0, -TABLE_HALF_SIZE[2])],
            colors=[TABLE_COLOR],
            fill_mode="solid",
        ),
        static=True,
    )
    h = TABLE_HALF_SIZE[0]
    o = (-0.85 * h, 0.6 * h, 0.0005)  # the table's back left corner, clear of the bodies and their labels
    n = 0.2 * h
    rec.log(
        f"{RERUN_WORLD}/axes",
        rr.Arrows3D(
            origins=[o, o, o],
            vectors=[(n, 0, 0), (0, n, 0), (0, 0, n)],
            colors=[(213, 94, 0), (0, 158, 115), (0, 114, 178)],
            radii=[0.0015],
            labels=["+x right", "+y front (away from the robot)", "+z up"],
            show_labels=True,
        ),
        static=True,
    )
    rec.log(
        f"{RERUN_WORLD}/robot",
        rr.Points3D([(0.0, -0.95 * h, 0.002)], radii=[0.003], colors=[(90, 90, 90)], labels=["robot side"], show_labels=True),
        static=True,
    )


def _times(t, shift: float) -> list:
    """The index columns of rows at sim_time `t` (seconds) of a trial that failed at `shift`:
    sim_time and since_failure (t - shift)."""
    t = np.asarray(t, dtype=float)
    return [rr.TimeColumn(RERUN_TIMELINE, duration=t), rr.TimeColumn(FAILURE_TIMELINE, duration=t - shift)]


def log_trajectory_columns(rec: rr.RecordingStream, root: str, traj: Trajectory, bodies: Sequence[str] | None = None,
                           shift: float = 0.0) -> None:
    """All poses of a trajectory with one send_columns call per body (sim_time in seconds, and
    since_failure: sim_time - `shift`); only `bodies` when given."""
    t = np.asarray(traj.t, dtype=float)
    for b, body in enumerate(traj.bodies):
        if bodies is not None and body not in bodies:
            continue
        rec.send_columns(
            f"{root}/{rr.escape_entity_path_part(body)}",
            indexes=_times(t, shift),
            columns=rr.Transform3D.columns(
                translation=np.asarray(traj.positions[b], dtype=np.float32),
                quaternion=np.asarray(traj.quaternions[b], dtype=np.float32),
            ),
        )


def log_trajectory_rows(rec: rr.RecordingStream, root: str, traj: Trajectory, shift: float = 0.0) -> None:
    """The same poses with one log call per pose (the slow way; kept for the benchmark)."""
    for k, t in enumerate(np.asarray(traj.t, dtype=float)):
        rec.set_time(RERUN_TIMELINE, duration=float(t))
        rec.set_time(FAILURE_TIMELINE, duration=float(t) - shift)
        for b, body in enumerate(traj.bodies):
            rec.log(
                f"{root}/{rr.escape_entity_path_part(body)}",
                rr.Transform3D(
                    translation=traj.positions[b, k],
                    quaternion=rr.Quaternion(xyzw=traj.quaternions[b, k]),
                ),
            )
    rec.reset_time()


def _scalars(rec: rr.RecordingStream, path: str, t: np.ndarray, v: np.ndarray, shift: float = 0.0) -> None:
    rec.send_columns(path, indexes=_times(t, shift),
                     columns=rr.Scalars.columns(scalars=np.asarray(v, dtype=float)))


def log_series(rec: rr.RecordingStream, spec: TaskSpec, trial: TrialReview, root: str, shift: float = 0.0) -> None:
    """Time series of the trial (`trial_series`): the failing body's height (cm) from its
    release, as run and for the fix, and the outcome (1 while the goal can still be reached, 0
    once it failed) with a marker at the moment it failed."""
    s = trial_series(spec, trial)
    if s is None:
        return
    rec.log(f"{root}/series/height/actual", rr.SeriesLines(colors=[(0, 114, 178)], names=[f"{s.body} (this trial)"], widths=[2.0]), static=True)
    _scalars(rec, f"{root}/series/height/actual", s.t, s.height_cm, shift)
    if s.fix_t is not None:
        rec.log(f"{root}/series/height/fix", rr.SeriesLines(colors=[GHOST_COLOR], names=[f"{s.body} (the fix)"], widths=[2.0]), static=True)
        _scalars(rec, f"{root}/series/height/fix", s.fix_t, s.fix_height_cm, shift)
    name = spec.outcome.name
    rec.log(f"{root}/series/outcome/{name}", rr.SeriesLines(colors=[(213, 94, 0)], names=[f"{name} still reachable"], widths=[2.0]), static=True)
    _scalars(rec, f"{root}/series/outcome/{name}", s.t_all, s.reachable, shift)
    if s.failed_k is not None:
        k, t = s.failed_k, s.t
        for path, value in ((f"{root}/series/height/failed", s.height_cm[k]), (f"{root}/series/outcome/failed", 0.0)):
            rec.log(path, rr.SeriesPoints(colors=[(213, 94, 0)], markers=["cross"], marker_sizes=[8.0], names=[f"failed ({t[k]:.2f} s)"]), static=True)
            _scalars(rec, path, t[k : k + 1], np.array([value]), shift)
        rec.send_columns(  # (not `log`: that would stamp the row with the wall time)
            f"{root}/events",
            indexes=_times([float(t[k])], shift),
            columns=rr.TextLog.columns(text=[f"{name} failed at {t[k]:.2f} s"], level=["WARN"]),
        )


ACTION_MARKER_COLOR = (0, 158, 115)  # Okabe-Ito bluish green: released, stood
ACTION_FAILED_COLOR = (213, 94, 0)  # vermillion: the action failed


def log_action_markers(rec: rr.RecordingStream, spec: TaskSpec, trial: TrialReview, root: str, shift: float = 0.0) -> None:
    """Per-action markers on the sim_time timeline of a multi-action trial's replay: a text
    log event when each action was released and when its outcome was decided (WARN if it
    failed), and marker series on the outcome plot (released: at 1; decided: 1 if the action
    succeeded, else 0)."""
    if trial.replay is None or not spec.actions or not trial.replay.action_ends:
        return
    events = action_events(spec, trial.replay)
    rec.send_columns(
        f"{root}/events",
        indexes=_times([t for t, *_ in events], shift),
        columns=rr.TextLog.columns(
            text=[text for _, _, text, _, _ in events],
            level=["WARN" if kind == "decided" and state != ACTION_SUCCESS else "INFO" for _, kind, _, _, state in events],
        ),
    )
    released = [(t, i) for t, kind, _, i, _ in events if kind == "released"]
    decided = [(t, i, state) for t, kind, _, i, state in events if kind == "decided"]
    rec.log(f"{root}/series/outcome/released", rr.SeriesPoints(colors=[ACTION_MARKER_COLOR], markers=["up"], marker_sizes=[6.0],
                                                               names=["action released"]), static=True)
    _scalars(rec, f"{root}/series/outcome/released", np.array([t for t, _ in released]), np.ones(len(released)), shift)
    rec.log(f"{root}/series/outcome/decided", rr.SeriesPoints(colors=[ACTION_MARKER_COLOR], markers=["diamond"], marker_sizes=[6.0],
                                                              names=["action decided (1 stood, 0 failed)"]), static=True)
    _scalars(rec, f"{root}/series/outcome/decided", np.array([t for t, _, _ in decided]),
             np.array([1.0 if state == ACTION_SUCCESS else 0.0 for _, _, state in decided]), shift)


def log_trial(
    rec: rr.RecordingStream,
    spec: TaskSpec,
    trial: TrialReview,
    intervals: Mapping[str, Any] | None = None,
    per_pose: bool = False,
    max_tree_nodes: int | None = None,
    cpt: OutcomeCPT | None = None,
) -> None:
    """Log one trial under trials/<trial_id>/: bodies, their poses over sim_time (re-simulated
    to rest, or recorded, or the setup), the ghost of the fix with its own trajectory and an
    arrow from the release pose to the corrected one, time series, the explanation, the search
    tree and the trial's cells of the CPT."""
    root = trial_root(trial.trial_id)
    world = f"{root}/{RERUN_WORLD}"
    bodies = scene_bodies(spec, trial.values)
    traj = trial.replay.trajectory if trial.replay is not None else trial.trajectory
    moving = set(traj.bodies) if traj is not None else set()
    shift = cursor_time(spec, trial)  # since_failure = sim_time - shift
    for body in bodies:
        path = f"{world}/{rr.escape_entity_path_part(body.name)}"
        rec.log(path, _shape_archetype(body.shape, body.color), static=True)
        if body.name not in moving:
            rec.log(
                path,
                rr.Transform3D(translation=body.position, quaternion=rr.Quaternion(xyzw=body.quaternion)),
                static=True,
            )
    if traj is not None:
        (log_trajectory_rows if per_pose else log_trajectory_columns)(rec, world, traj, shift=shift)
    e = trial.explanation or {}
    ghost_values = trial.fix.values if trial.fix is not None else trial.solution_values
    if ghost_values is not None:
        label = fix_label(spec, e)
        fix_traj = trial.fix.trajectory if trial.fix is not None else None
        # A multi-action task: the ghost starts at the earliest action the solution corrects
        # (its body labelled, the arrow at its release), whichever action failed.
        released_by = action_bodies(spec)
        action_of_body = {b: i for i, b in released_by.items()}
        corrected = corrected_actions(spec, e) if released_by else []
        first_corrected = released_by.get(corrected[0]) if corrected else None
        ends = trial.replay.action_ends if trial.replay is not None else ()
        fix_ends = trial.fix.action_ends if trial.fix is not None else ()
        pairs = [(b, g) for b, g in zip(bodies, scene_bodies(spec, ghost_values)) if not _same_setup(b, g)]
        if corrected:  # the bodies of the corrected actions and of those after them
            pairs = [(b, g) for b, g in pairs if action_of_body.get(g.name, 0) >= corrected[0]]
            pairs.sort(key=lambda bg: bg[1].name != first_corrected)
        arrows_o, arrows_v = [], []
        first = True
        for body, ghost in pairs:
            path = f"{world}/ghost/{rr.escape_entity_path_part(ghost.name)}"
            rec.log(path, _shape_archetype(ghost.shape, GHOST_COLOR, ghost=True, label=label if first else None), static=True)
            first = False
            action = action_of_body.get(ghost.name)
            g0 = np.asarray(ghost.position, dtype=float)
            if fix_traj is not None and ghost.name in fix_traj.bodies:
                g0 = fix_traj.positions[fix_traj.bodies.index(ghost.name), release_index(fix_traj, fix_ends, action)]
                log_trajectory_columns(rec, f"{world}/ghost", fix_traj, bodies=[ghost.name], shift=shift)
            else:
                rec.log(path, rr.Transform3D(translation=ghost.position, quaternion=rr.Quaternion(xyzw=ghost.quaternion)), static=True)
            a0 = np.asarray(body.position, dtype=float)
            if traj is not None and body.name in traj.bodies:
                a0 = np.asarray(traj.positions[traj.bodies.index(body.name), release_index(traj, ends, action)], dtype=float)
            if (not corrected or action in corrected) and np.linalg.norm(g0 - a0) > 1e-4:
                arrows_o.append(a0), arrows_v.append(g0 - a0)
        if arrows_o:
            rec.log(
                f"{world}/fix_arrow",
                rr.Arrows3D(origins=arrows_o, vectors=arrows_v, colors=[GHOST_COLOR], radii=[0.0015]),
                static=True,
            )
    log_series(rec, spec, trial, root, shift)
    log_action_markers(rec, spec, trial, root, shift)
    drawing = tree_drawing(spec, e, max_tree_nodes)
    table = tree_table(drawing) if drawing is not None else ""
    rec.log(
        f"{root}/explanation",
        rr.TextDocument(explanation_markdown(spec, trial, intervals) + table, media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    if drawing is not None:
        log_tree(rec, f"{root}/tree", drawing)
    else:
        rec.log(f"{root}/{TREE_NOTE}", rr.TextDocument(tree_note(e), media_type=rr.MediaType.MARKDOWN), static=True)
    if cpt is not None:
        cells = []
        for states, color, text in (
            (e.get("intervals") or {}, (255, 255, 255), f"this trial, P {_fmt_p(e.get('p_now'))[:4]}"),
            (e.get("solution_intervals") or {}, TREE_COLORS["fix"], f"fix, P {_fmt_p(e.get('p_solution'))[:4]}"),
        ):
            cell = cpt_cell(cpt, states) if states else None
            if cell is not None:
                cells.append((cell, color, text))
        if cells:
            rec.log(
                f"{CPT_ROOT}/cells/{rr.escape_entity_path_part(str(trial.trial_id))}",
                rr.Boxes2D(
                    mins=[(c * CPT_CELL, r * CPT_CELL) for (r, c), _, _ in cells],
                    sizes=[(CPT_CELL, CPT_CELL)] * len(cells),
                    colors=[col for _, col, _ in cells],
                    radii=[1.5],
                    labels=[text for _, _, text in cells],
                    show_labels=True,
                    draw_order=10.0,
                ),
                static=True,
            )


def log_model(rec: rr.RecordingStream, cpt: OutcomeCPT | None) -> None:
    """The outcome's CPT as a tensor (one axis per parent), a heat map with axes and colour
    scale, and a legend."""
    if cpt is None:
        return
    p = np.asarray(cpt.p_goal, dtype=np.float32)
    names = list(cpt.parents)
    if p.ndim == 0:  # no parents: P(goal) alone
        p, names = p.reshape(1), [cpt.outcome]
    rec.log(f"{MODEL_ROOT}/cpt", rr.Tensor(p, dim_names=names, value_range=(0.0, 1.0)), static=True)
    log_cpt(rec, CPT_ROOT, cpt)
    rec.log(f"{MODEL_ROOT}/legend", rr.TextDocument(cpt_legend(cpt), media_type=rr.MediaType.MARKDOWN), static=True)


def _cpt_view(review: Review, name: str, trial_id: str | None = None) -> rrb.Spatial2DView:
    lab = cpt_labels(review.cpt)
    x, y = lab.x_range, lab.y_range
    contents = [f"+ /{CPT_ROOT}/image", f"+ /{CPT_ROOT}/scale", f"+ /{CPT_ROOT}/no_data", f"+ /{CPT_ROOT}/labels"]
    if trial_id is not None:
        contents.append(f"+ /{CPT_ROOT}/cells/{rr.escape_entity_path_part(str(trial_id))}")
    return rrb.Spatial2DView(origin=f"/{CPT_ROOT}", contents=contents, name=name,
                             visual_bounds=rrb.VisualBounds2D(x_range=x, y_range=y))


def review_blueprint(review: Review) -> rrb.Blueprint:
    """One tab per trial after an index tab; every tab has views of its own (a view is never
    placed in two containers): the 3D replay with the height and outcome time series under it;
    the explanation, the search tree and the CPT beside it. The index tab is open (the served
    page opens the first trial's once loaded) and the time panel shows `since_failure`, paused."""
    with_cpt = review.cpt is not None
    index_views: list[Any] = [rrb.TextDocumentView(origin=INDEX_ENTITY, name="Trials")]
    if with_cpt:
        index_views.append(
            rrb.Vertical(
                _cpt_view(review, "P(success | parents)"),
                rrb.TextDocumentView(origin=f"{MODEL_ROOT}/legend", name="CPT axes"),
                row_shares=[3, 2],
            )
        )
    tabs: list[Any] = [rrb.Horizontal(*index_views, column_shares=[3, 2] if with_cpt else None, name="Index")]
    for t in review.trials:
        root = trial_root(t.trial_id)
        eye, target = fitted_eye(review.spec, t)  # fitted to the trial's bodies
        name = tab_name(t)
        drawing = tree_drawing(review.spec, t.explanation or {}, review.max_tree_nodes)
        series = trial_series(review.spec, t)
        # The legends where they cover neither the failure's marker nor (most of) the lines.
        corners = legend_corners(series) if series is not None else ("RightTop", "RightTop")
        tree_kw = {} if drawing is None else {"visual_bounds": rrb.VisualBounds2D(x_range=drawing.x_range, y_range=drawing.y_range)}
        left = rrb.Vertical(
            rrb.Spatial3DView(
                origin="/",
                contents=[f"+ /{RERUN_WORLD}/**", f"+ /{root}/{RERUN_WORLD}/**"],
                name=f"{name}: replay (magenta: the fix)",
                eye_controls=rrb.EyeControls3D(position=eye, look_target=target, eye_up=(0.0, 0.0, 1.0)),
            ),
            rrb.Horizontal(
                rrb.TimeSeriesView(origin=f"/{root}/series/height", name="height (cm)",
                                   plot_legend=rrb.PlotLegend(corner=corners[0])),
                rrb.TimeSeriesView(origin=f"/{root}/series/outcome", name="outcome",
                                   axis_y=rrb.ScalarAxis(range=OUTCOME_RANGE), plot_legend=rrb.PlotLegend(corner=corners[1])),
            ),
            row_shares=[3, 1],
        )
        right = [
            rrb.TextDocumentView(origin=f"/{root}/explanation", name="Explanation"),
            rrb.Spatial2DView(origin=f"/{root}/tree", name="Search tree", **tree_kw) if drawing is not None
            else rrb.TextDocumentView(origin=f"/{root}/{TREE_NOTE}", name="Search tree"),
        ]
        if with_cpt:
            right.append(_cpt_view(review, "P(success | parents)", t.trial_id))
        tabs.append(
            rrb.Horizontal(
                left,
                rrb.Vertical(*right, row_shares=list(RIGHT_SHARES) if with_cpt else [1, 1]),
                column_shares=[3, 2],
                name=name,
            )
        )
    return rrb.Blueprint(
        # The index first: the viewer draws it several times faster than a trial's tab while the
        # recording loads; the served page then opens the first trial's (`viewer.cursor_script`).
        rrb.Tabs(*tabs, active_tab=0),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # Paused on since_failure: the served page puts the cursor at 0, every trial's failure.
        rrb.TimePanel(state="collapsed", timeline=FAILURE_TIMELINE, play_state="paused"),
        auto_views=False,
    )


def log_review(rec: rr.RecordingStream, review: Review, per_pose: bool = False, progress=None) -> None:
    """Log a whole review into `rec`: the scene, the model, the index and every trial
    (`progress(1)` as each trial is logged)."""
    log_scene(rec)
    log_model(rec, review.cpt)
    rec.log(
        INDEX_ENTITY,
        rr.TextDocument(index_markdown(review.spec, review.trials, trial_root), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )
    for t in _each(review.trials, progress):
        log_trial(rec, review.spec, t, review.intervals, per_pose=per_pose, max_tree_nodes=review.max_tree_nodes, cpt=review.cpt)


def new_recording(spec: TaskSpec, recording_id: str | None = None) -> rr.RecordingStream:
    """A headless recording stream of the whyfail app (the id is stable per task by default, so
    the same review gives the same recording id)."""
    return rr.RecordingStream(
        RERUN_APP_ID,
        recording_id=recording_id or f"{RERUN_APP_ID}-review-{spec.name}",
        send_properties=False,
    )


def save_review(path, review: Review, per_pose: bool = False, progress=None) -> None:
    """Write `review` with its blueprint to the .rrd file `path` (the caller makes it atomic).

    per_pose=True logs the trajectories one pose per call (the slow way, for the benchmark);
    `progress(1)` as each trial is logged."""
    rec = new_recording(review.spec)
    rec.save(str(path), default_blueprint=review_blueprint(review))
    log_review(rec, review, per_pose=per_pose, progress=progress)
    rec.flush()
    rec.disconnect()


def connect_review(url: str, review: Review) -> None:
    """Stream `review` to a running viewer or server at `url` (rerun+http://host:port/proxy)."""
    rec = new_recording(review.spec)
    rec.connect_grpc(url, default_blueprint=review_blueprint(review))
    log_review(rec, review)
    rec.flush()
    rec.disconnect()
