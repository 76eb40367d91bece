"""learn's one read of a Parquet table (nulls, real rows, sliced batches, bad rows named by
trial id), its pgmpy-free XMLBIF writer, and its DAG picture."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from pipeline.causal import bn as bnlib
from pipeline.causal.data import encode_table, frame_source, parquet_source, trial_id_reader
from pipeline.causal.model import fit_model
from pipeline.causal.params import CVParams, LearnParams
from pipeline.causal.plot import COLOURS, write_dag_png
from pipeline.causal.xmlbif import xmlbif_text
from pipeline.errors import TableError
from pipeline.tasks import load_task
from planted import cube_frame, sphere_frame, to_arrow

CUBE = load_task("cube_stacking")
SPHERE = load_task("sphere_dropping")


def _table_with_gaps(tmp_path, n=3000):
    """A cube table with Arrow nulls (not NaN) in a value, a category and the outcome, real
    rows and a null source, written in small row groups."""
    df = cube_frame(n, seed=4)
    t = to_arrow(df, CUBE)
    cols = {name: t.column(name).to_pylist() for name in t.column_names}
    cols["xOff"][10] = None
    cols["colorUp"][20] = None
    cols["onTop"][30] = None
    cols["source"][40] = "real"
    cols["source"][41] = None
    table = pa.table({name: pa.array(v, type=t.schema.field(name).type) for name, v in cols.items()}, schema=t.schema)
    path = tmp_path / "trials.parquet"
    pq.write_table(table, path, row_group_size=700)
    return path, df


def test_parquet_read_equals_the_frame_count_by_count(tmp_path):
    path, df = _table_with_gaps(tmp_path)
    params = LearnParams(missing="drop", batch_size=500, cv=CVParams(folds=5, seed=3))
    source, _ = parquet_source(path, ["source", *CUBE.model_nodes], params.batch_size)
    enc = encode_table(source, CUBE, params, str(path), trial_id_at=trial_id_reader(path))
    assert enc.n_sim_rows == len(df) - 2  # the real row and the null source are not learned from
    assert enc.n_dropped == 3 and enc.dropped == {"xOff": 1, "colorUp": 1, "onTop": 1}
    assert enc.n_rows == len(df) - 5 == int(enc.counts.sum())
    # The same rows handed over in memory (NaN, None) give the same counts, whatever the batches.
    keep = df.drop(index=[10, 20, 30, 40, 41])
    ref = encode_table(frame_source(keep[CUBE.model_nodes], batch_size=999), CUBE, params)
    assert np.array_equal(enc.counts, ref.counts)
    assert enc.intervals == ref.intervals
    # Hand check of one margin: the outcome's counts are the table's own.
    assert enc.total.sum(axis=tuple(range(enc.total.ndim - 1))).tolist() == [
        int((~keep["onTop"]).sum()), int(keep["onTop"].sum())]


def test_a_missing_value_names_its_trial_read_from_the_file(tmp_path):
    path, df = _table_with_gaps(tmp_path)
    params = LearnParams(batch_size=500)  # missing: fail
    source, _ = parquet_source(path, ["source", *CUBE.model_nodes], params.batch_size)
    with pytest.raises(TableError, match=rf"'xOff' has 1 missing.*trial {df['trial_id'][10]}\b"):
        encode_table(source, CUBE, params, str(path), trial_id_at=trial_id_reader(path))


def test_an_infinite_value_in_a_later_batch_names_its_trial(tmp_path):
    df = cube_frame(2000, seed=5)
    df.loc[1234, "dropOff"] = np.inf
    path = tmp_path / "t.parquet"
    pq.write_table(to_arrow(df, CUBE), path, row_group_size=300)
    source, _ = parquet_source(path, ["source", *CUBE.model_nodes], 256)
    with pytest.raises(TableError, match=rf"'dropOff': 1 infinite value.*trial {df['trial_id'][1234]}$"):
        encode_table(source, CUBE, LearnParams(batch_size=256), str(path), trial_id_at=trial_id_reader(path))


@pytest.mark.parametrize("estimator", ["mle", "bdeu"])
def test_xmlbif_text_is_pgmpys_byte_for_byte(estimator):
    m = fit_model(sphere_frame(8000, seed=6), SPHERE, LearnParams(estimator=estimator, cv=CVParams(folds=0)))
    ours = xmlbif_text(m.nodes, m.state_names, m.cpts)
    bn = bnlib.to_pgmpy(m.nodes, m.state_names, m.cpts)
    from pgmpy.readwrite import XMLBIFWriter

    assert ours == str(XMLBIFWriter(bn))
    assert "<GIVEN>" in ours and ours.count("<DEFINITION>") == len(m.nodes)


def test_dag_png_draws_each_arc_in_its_colour(tmp_path):
    nodes = ["a", "b", "c", "out"]
    edges = [("a", "out"), ("b", "out"), ("c", "b")]
    origin = {("a", "out"): "orient", ("b", "out"): "v-structure", ("c", "b"): "deterministic"}
    path = tmp_path / "dag.png"
    write_dag_png(path, nodes, edges, origin, "out", "t")
    img = Image.open(path).convert("RGB")
    assert img.size == (800, 500)
    colours = {c for _, c in img.getcolors(maxcolors=1 << 20)}

    def present(hex_colour):
        rgb = tuple(int(hex_colour[i : i + 2], 16) for i in (1, 3, 5))
        return rgb in colours

    assert present(COLOURS["orient"]) and present(COLOURS["deterministic"])
    assert not present(COLOURS["required"])  # no required arc, no green (grey is in antialiased text)
