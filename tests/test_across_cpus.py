"""Across CPUs: the tiny pipeline gives the same bytes when numpy and OpenBLAS run other
kernels, as they do on another CPU.

numpy dispatches its ufuncs (exp, log, power, arctan, ...) by the CPU's vector extensions
and OpenBLAS picks its BLAS kernels (dot, gemv, gemm, LAPACK's solve) by CPU model; both
round differently from one kernel to another. A fresh clone on an AVX2 machine once rewrote
18 outputs of a dvc.lock made on an AVX-512 one (np.linalg.norm in the cube release and the
ROS 2 bag reader, `@` and np.linalg.solve in adapt). Here one clone runs as this machine
does and the other with its newest numpy kernels switched off (NPY_DISABLE_CPU_FEATURES)
and another OpenBLAS kernel forced (OPENBLAS_CORETYPE, one this CPU can run): every output
in dvc.lock must be the same bytes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.test_end_to_end import _env, _fresh_clone

pytestmark = pytest.mark.slow

# OpenBLAS kernels, newest first, with the CPU flags each needs (/proc/cpuinfo names).
CORETYPES = (
    ("SkylakeX", {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"}),
    ("Haswell", {"avx2", "fma"}),
    ("Sandybridge", {"avx"}),
    ("Nehalem", {"sse4_2"}),
)

PROBE = """
import json, numpy as np, threadpoolctl
from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
rng = np.random.default_rng(0)
x = rng.normal(size=(200, 3))
a = rng.normal(size=(40, 5))
probe = [float(np.linalg.norm(r)) for r in x] + (a.T @ a).ravel().tolist() + np.exp(x[:, 0]).tolist()
blas = [i.get("architecture") for i in threadpoolctl.threadpool_info() if i.get("internal_api") == "openblas"]
print(json.dumps({"found": [f for f in __cpu_dispatch__ if __cpu_features__.get(f)], "blas": blas, "probe": probe}))
"""


def _probe(env: dict[str, str]) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return set(line.partition(":")[2].split())


def _other_kernels() -> dict[str, str]:
    """The environment of a stand-in for another CPU: numpy's newest dispatch targets this
    CPU has switched off (the oldest one kept, or the only one dropped), and an OpenBLAS
    kernel other than the one it picks here that this CPU can still run."""
    here = _probe(_env())
    found = here["found"]
    env = {"NPY_DISABLE_CPU_FEATURES": " ".join(found[1:] if len(found) > 1 else found)}
    flags = _cpu_flags()
    default = {b.lower() for b in here["blas"] if b}
    for name, needs in CORETYPES:
        if name.lower() not in default and needs <= flags:
            env["OPENBLAS_CORETYPE"] = name
            break
    return {k: v for k, v in env.items() if v}


def _outputs(work: Path) -> dict[str, str]:
    lock = yaml.safe_load((work / "dvc.lock").read_text())
    return {o["path"]: o["md5"] for s in lock["stages"].values() for o in s.get("outs", [])}


def test_the_tiny_pipeline_is_the_same_bytes_with_other_numpy_and_blas_kernels(tmp_path):
    other = _other_kernels()
    if not other:
        pytest.skip("this CPU offers numpy and OpenBLAS no other kernels to run")
    # The stand-in really computes differently (else the comparison below proves nothing).
    assert _probe(_env())["probe"] != _probe({**_env(), **other})["probe"], other
    works = [tmp_path / "here", tmp_path / "other"]
    for w, message in zip(works, ["tiny params", "tiny params, other kernels"]):
        _fresh_clone(w, message)
    envs = [_env(), {**_env(), **other}]
    logs = [(w.parent / f"{w.name}.log").open("w+") for w in works]
    try:
        procs = [subprocess.Popen(["dvc", "repro"], cwd=w, env=e, stdout=f, stderr=subprocess.STDOUT)
                 for w, e, f in zip(works, envs, logs)]
        try:
            codes = [p.wait(timeout=3000) for p in procs]
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        for w, code, f in zip(works, codes, logs):
            f.seek(0)
            assert code == 0, f"dvc repro in {w} failed ({code}):\n{f.read()[-6000:]}"
    finally:
        for f in logs:
            f.close()
    here, there = (_outputs(w) for w in works)
    assert here.keys() == there.keys()
    differ = sorted(p for p in here if here[p] != there[p])
    assert not differ, f"with {other}, {len(differ)} of {len(here)} outputs differ: {differ}"
    assert len(here) > 40  # every stage's outputs were compared
