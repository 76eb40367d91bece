"""The review's words (pipeline.review.text): the explanation markdown as saved in the .rrd."""

from __future__ import annotations

import os

os.environ.setdefault("RERUN_ANALYTICS", "0")

from review_helpers import CUBE, column, read_rrd  # noqa: E402 (tests/review/review_helpers.py)

from pipeline.review.log import trial_root  # noqa: E402


def test_explanation_markdown(cube_review):
    path, review, records, *_ = cube_review
    ents = read_rrd(path)
    rec = records[0]
    text = column(ents["/" + trial_root(rec["trial_id"]) + "/explanation"], "TextDocument:text")[0][0]
    assert column(ents["/" + trial_root(rec["trial_id"]) + "/explanation"], "TextDocument:media_type")[0] == ["text/markdown"]
    assert text.startswith("# The upper cube was stacked too high.\n")  # the sentence first, as a heading
    assert "P(success) now: **0.310**" in text and "at the closest solution: **0.930**" in text
    assert "**P(success) 0.310 → 0.930** by moving **dropOff**" in text
    # Above the fold: the P values and other solutions come before the outcome and the table.
    assert text.index("P(success) now") < text.index("Other minimal solutions") < text.index("**Failed**") < text.index("| variable |")
    assert "the goal was onTop = True, i.e. *the upper cube stayed on top of the lower cube*" in text
    z_now, z_sol = rec["intervals"]["dropOff"], rec["solution_intervals"]["dropOff"]
    assert f"**{z_now} (" in text and f"**{z_sol} (" in text and "(changed)" in text
    assert f"{rec['values']['xOff'] * 100:.2f} cm" in text
    if rec["other_solutions"]:
        assert "**Other minimal solutions (1)**" in text and "too far to the right" in text
    nf = records[1]
    text_nf = column(ents["/" + trial_root(nf["trial_id"]) + "/explanation"], "TextDocument:text")[0][0]
    assert text_nf.startswith("# No parametrization reaches epsilon = 0.8.") and "0.310" in text_nf


def test_the_ghost_label_lists_the_moved_variables_only():
    """Only what the closest solution moves, by name, in spec order, with its interval there."""
    from pipeline.review.text import fix_label

    start = {"xOff": "x3", "yOff": "y3", "dropOff": "z5", "colorUp": "Red", "colorDown": "Blue"}
    rec = {"found": True, "changed": ["dropOff"], "solution_intervals": {**start, "dropOff": "z4"}, "p_solution": 0.926,
           "tree": [{"id": 0, "parent": None, "intervals": start}]}
    assert fix_label(CUBE, rec) == "fix: dropOff → z4, P = 0.93"
    rec.update(changed=["yOff", "xOff"], solution_intervals={**start, "xOff": "x2", "yOff": "y4"})
    assert fix_label(CUBE, rec) == "fix: xOff → x2, yOff → y4, P = 0.93"
    assert fix_label(CUBE, {"found": False}) is None
