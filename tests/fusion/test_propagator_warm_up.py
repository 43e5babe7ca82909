"""``make install``'s propagator warm-up (da4ad.fusion.propagator.warm_up): with numba it compiles
the one-call loop into numba's on-disk cache, and an ESKF run in a later process loads that
compiled loop instead of compiling another; without numba it is a no-op that names the numpy
path. Each case runs in a fresh process with its own NUMBA_CACHE_DIR (numba reads it at import)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
WARM_UP = "from da4ad.fusion.propagator import warm_up; print(warm_up())"
# an ESKF over a short simulated drive with the default fusion config: a replay's propagations
RUN = (f"import sys; sys.path.insert(0, {str(HERE)!r})\n"
       "from fusion_testkit import drive_dataset, matched_config\n"
       "from da4ad.fusion.dataset import run_dataset\n"
       "from da4ad.fusion.eskf import Eskf\n"
       "ds, _ = drive_dataset(3.0, 1)\n"
       "print(len(run_dataset(Eskf(matched_config()), ds).outputs))\n")


def python(code: str, cache: Path) -> str:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def compiled(cache: Path) -> list[str]:
    """The compiled specializations of the propagator's loop in ``cache``."""
    return sorted(p.name for p in cache.rglob("propagator._propagate_loops-*.nbc"))


def test_without_numba_the_warm_up_is_the_numpy_path(tmp_path):
    blocked = "import sys; sys.modules['numba'] = None\n"  # import numba raises ImportError
    assert python(blocked + WARM_UP, tmp_path) == "numpy"
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba is not installed")
def test_the_warm_up_compiles_what_a_later_run_loads(tmp_path):
    assert python(WARM_UP, tmp_path) == "numba"
    after_warm_up = compiled(tmp_path)
    assert len(after_warm_up) == 1
    assert int(python(RUN, tmp_path)) > 100
    assert compiled(tmp_path) == after_warm_up  # the run found the warm-up's loop: none compiled
