"""simulate, prevent and sim2real's jobs on a real Ray cluster of several nodes on this machine
(Ray's own multi-node test cluster: a head and worker nodes, each its own raylet): the same
bytes as the process pool, with many more chunks than the window, a worker killed mid-chunk,
a node removed mid-run, a chunk deleted between runs, and the clear errors of a cluster that
does not answer or lacks a module."""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import pytest

from pipeline import schema
from pipeline.errors import ParamsError, SimulationError
from pipeline.simulate import make_plan, run_simulation
from tests.factories import kill_a_ray_chunk_worker

ray = pytest.importorskip("ray")
# Each test starts a cluster of its own (a head and a worker node): the slowest file.
pytestmark = pytest.mark.slow
cluster_utils = pytest.importorskip("ray.cluster_utils")

PROV = {"whyfail_version": "test"}
# 13 chunks of 2 cube trials: more than 3x the window of a 2-CPU cluster (2 x 2 CPUs = 4).
TRIALS, CHUNK = 26, 2


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob(schema.CHUNK_GLOB))}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def cluster(monkeypatch):
    """A head (1 CPU) and one worker node (1 CPU) on this machine; RAY_ADDRESS names the head."""
    c = cluster_utils.Cluster(initialize_head=True, connect=False,
                              head_node_args={"num_cpus": 1, "include_dashboard": False})
    node = c.add_node(num_cpus=1)
    c.wait_for_nodes()
    monkeypatch.setenv("RAY_ADDRESS", c.address)
    try:
        yield c, node
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


@pytest.fixture(scope="module")
def pool_chunks(tmp_path_factory):
    """The process pool's chunks of the plan the cluster runs (the reference bytes)."""
    out = tmp_path_factory.mktemp("pool")
    run_simulation(make_plan("cube_stacking", TRIALS, seed=5, chunk_size=CHUNK), out, PROV, workers=2)
    return _files(out)


def test_many_more_chunks_than_the_window_all_arrive_the_same_bytes(cluster, pool_chunks, tmp_path):
    summary = run_simulation(make_plan("cube_stacking", TRIALS, seed=5, chunk_size=CHUNK), tmp_path, PROV,
                             executor="ray", workers=2)
    assert summary.chunks_written == 13 == len(pool_chunks)
    assert _files(tmp_path) == pool_chunks
    # a chunk deleted between runs is redone, the same bytes, and nothing else is simulated
    (tmp_path / schema.chunk_name(7)).unlink()
    again = run_simulation(make_plan("cube_stacking", TRIALS, seed=5, chunk_size=CHUNK), tmp_path, PROV,
                           executor="ray", workers=2)
    assert (again.chunks_resumed, again.chunks_written, again.simulated) == (12, 1, 2)
    assert _files(tmp_path) == pool_chunks


def test_a_worker_killed_mid_chunk_is_retried_and_changes_no_byte(cluster, tmp_path):
    # chunks of 100 trials (~0.2-1 s each): long enough to be caught running
    plan = make_plan("cube_stacking", 1000, seed=6, chunk_size=100)
    ref = tmp_path / "pool"
    run_simulation(plan, ref, PROV, workers=2)
    killed: list[int] = []
    killer = threading.Thread(target=kill_a_ray_chunk_worker, args=(killed,), daemon=True)
    killer.start()
    run_simulation(plan, tmp_path / "ray", PROV, executor="ray", workers=2, retries=2)
    killer.join(timeout=5)
    if not killed:
        pytest.skip("no Ray worker was caught running a chunk (a loaded host)")
    assert _files(tmp_path / "ray") == _files(ref)


def test_a_node_removed_mid_run_moves_its_chunks_to_the_others(cluster, tmp_path):
    c, node = cluster
    plan = make_plan("cube_stacking", 1000, seed=7, chunk_size=100)
    ref = tmp_path / "pool"
    run_simulation(plan, ref, PROV, workers=2)
    removed = []

    def remove_when_busy() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if len(list((tmp_path / "ray").glob(schema.CHUNK_GLOB))) >= 2:
                c.remove_node(node, allow_graceful=False)
                removed.append(time.monotonic())
                return
            time.sleep(0.02)

    t = threading.Thread(target=remove_when_busy, daemon=True)
    t.start()
    summary = run_simulation(plan, tmp_path / "ray", PROV, executor="ray", workers=2, retries=3)
    t.join(timeout=30)
    assert removed, "the node was not removed during the run"
    assert summary.chunks_written == 10
    assert _files(tmp_path / "ray") == _files(ref)


def test_an_address_that_does_not_answer_is_a_clear_error_within_30_s(monkeypatch, tmp_path):
    address = f"127.0.0.1:{_free_port()}"
    monkeypatch.setenv("RAY_ADDRESS", address)
    t0 = time.monotonic()
    with pytest.raises(ParamsError, match=rf"RAY_ADDRESS={address}: no Ray cluster answered at {address} within"):
        run_simulation(make_plan("cube_stacking", 4, chunk_size=2), tmp_path, PROV, executor="ray", workers=1)
    assert time.monotonic() - t0 < 30
    assert not ray.is_initialized()


def test_a_node_without_pybullet_fails_at_its_first_task_naming_it(monkeypatch, tmp_path):
    # a worker node whose Python finds a "pybullet" that cannot be imported: its raylet's
    # workers start with PYTHONPATH pointing at it
    shadow = tmp_path / "shadow"
    shadow.mkdir()
    (shadow / "pybullet.py").write_text("raise ModuleNotFoundError(\"No module named 'pybullet'\", name='pybullet')\n")
    c = cluster_utils.Cluster(initialize_head=True, connect=False,
                              head_node_args={"num_cpus": 0, "include_dashboard": False})
    try:
        bad = c.add_node(num_cpus=1, env_vars={"PYTHONPATH": f"{shadow}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"})
        c.wait_for_nodes()
        monkeypatch.setenv("RAY_ADDRESS", c.address)
        t0 = time.monotonic()
        with pytest.raises(SimulationError) as e:
            run_simulation(make_plan("cube_stacking", 4, chunk_size=2), tmp_path / "out", PROV, executor="ray",
                           workers=1, retries=0)
        msg = str(e.value)
        assert "a Ray worker cannot run whyfail's jobs: missing pybullet (ModuleNotFoundError" in msg, msg
        assert f"on node {bad.node_ip_address} (id {bad.node_id[:12]}, host {socket.gethostname()})" in msg, msg
        assert msg.count(" on node ") == 1  # the head, which has pybullet, is not named
        assert "on every node of the cluster" in msg and time.monotonic() - t0 < 120
        assert not list((tmp_path / "out").glob(schema.CHUNK_GLOB))
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


@pytest.fixture(scope="module")
def cube_data(tmp_path_factory):
    """A small cube pipeline: 400 simulated trials and the tiago sheet of recordings/real,
    tabulated, and a 3-bin model learned from them."""
    from pipeline.cli import main

    root = tmp_path_factory.mktemp("cube")
    real = Path(__file__).resolve().parents[2] / "recordings" / "real" / "cube_stacking"
    assert main(["simulate", "cube_stacking", "--trials", "400", "--chunk-size", "400", "--workers", "1",
                 "--out", str(root / "sim")]) == 0
    assert main(["ingest", str(real / "tiago-2026-11-30.csv"), "--out", str(root / "real")]) == 0
    assert main(["tabulate", str(root / "sim"), str(root / "real"), "--task", "cube_stacking",
                 "--out", str(root / "data")]) == 0
    params = root / "params.yaml"
    params.write_text(
        "learn:\n  tasks:\n    cube_stacking:\n      bins: {xOff: 3, yOff: 3, dropOff: 3}\n      cv: {folds: 0}\n"
        "prevent:\n  episodes: {cube_stacking: 600}\n  profiles: [default, reality-gap]\n  resamples: 100\n"
        "advise:\n  epsilon: 0.8\n  min_support: 5\n  margin: 0.5\n"
        "sim2real:\n  resamples: 100\n  sim_trials_per_point: 2\n  adapted: false\n"
    )
    assert main(["learn", str(root / "data" / schema.TRIALS_FILE), "--task", "cube_stacking",
                 "--out", str(root / "model"), "--params", str(params)]) == 0
    return root, params


def test_prevent_on_the_cluster_gives_the_pools_bytes(cluster, cube_data, tmp_path):
    from pipeline.cli import main

    root, params = cube_data
    outs = {}
    for name, extra in (("pool", ["--workers", "2"]), ("ray", ["--executor", "ray", "--workers", "2"])):
        outs[name] = tmp_path / f"{name}.json"
        assert main(["prevent", str(root / "model"), "--out", str(outs[name]), "--params", str(params), *extra]) == 0
    # 2 profiles x 600 episodes in parts of 250: 6 jobs, more than the cluster's 2 CPUs
    assert outs["ray"].read_bytes() == outs["pool"].read_bytes()
    assert b'"episodes": 600' in outs["ray"].read_bytes()


def test_sim2real_reference_trials_on_the_cluster_give_the_pools_bytes(cluster, cube_data, tmp_path):
    from pipeline.cli import main

    root, params = cube_data
    got = {}
    for name, extra in (("pool", ["--workers", "1"]), ("ray", ["--executor", "ray"])):
        out = tmp_path / name
        assert main(["sim2real", str(root / "model"), str(root / "data" / schema.TRIALS_FILE), "--out", str(out),
                     "--plots", str(out / "plots"), "--params", str(params), *extra]) == 0
        got[name] = {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    # the figures drawn on the nodes came back to the driver's folder, the same bytes
    assert got["ray"] == got["pool"] and "sim2real.json" in got["ray"]
    assert any(name.startswith("plots/") and name.endswith(".png") for name in got["ray"])


def test_a_shipped_folder_arrives_whole_where_the_original_is_gone(tmp_path):
    import pickle

    from pipeline.cluster import Shipped, local

    src = tmp_path / "model"
    (src / "sub").mkdir(parents=True)
    (src / "network.bif").write_bytes(b"net")
    (src / "sub" / "x.json").write_bytes(b"{}")
    sent = pickle.dumps(Shipped(src))
    for f in sorted(src.rglob("*"), reverse=True):
        f.unlink() if f.is_file() else f.rmdir()
    got = local(pickle.loads(sent))
    assert got.name == "model" and got != src
    assert {p.relative_to(got).as_posix(): p.read_bytes() for p in got.rglob("*") if p.is_file()} == {
        "network.bif": b"net", "sub/x.json": b"{}"}
    assert local(pickle.loads(sent)) == got  # written once, found again
    assert local(src) == src  # a plain path is left as it is
    one = tmp_path / "t.parquet"
    one.write_bytes(b"PAR1")
    assert local(pickle.loads(pickle.dumps(Shipped(one)))).read_bytes() == b"PAR1"
