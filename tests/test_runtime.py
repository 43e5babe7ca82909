"""da4ad.runtime: with the malloc thresholds set, three freed 16 MiB blocks are reused instead of
being returned to the OS and faulted in again (counted as minor page faults in a fresh interpreter)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

SCRIPT = """
import json, resource
import numpy as np
from da4ad.runtime import retain_freed_memory

def faults_per_cycle():
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        blocks = [np.empty(16 << 20, np.uint8) for _ in range(3)]
        for b in blocks:
            b[::4096] = 1  # touch every page
        del blocks  # 48 MiB free at the heap top: over glibc's self-adjusted trim threshold (32 MiB)
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 5

faults_per_cycle()  # glibc's thresholds settle after the first frees
before = faults_per_cycle()
applied = retain_freed_memory()
faults_per_cycle()  # the heap grows once under the new thresholds
after = faults_per_cycle()
print(json.dumps({"before": before, "after": after, "applied": applied}))
"""
# at least one fault per 2 MiB of the 48 MiB cycled (numpy asks for transparent huge pages on large
# arrays; with 4 KiB pages a cycle takes 12288)
MIN_FAULTS_PER_CYCLE = 48 // 2
GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
_CLEAN = {k: v for k, v in os.environ.items()
          if k not in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES", "LD_PRELOAD")}


def _run(env: dict[str, str]) -> dict:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True, env=env)
    return json.loads(out.stdout)


@pytest.mark.skipif(not GLIBC, reason="glibc malloc only")
def test_freed_memory_is_reused_instead_of_faulted_in_again() -> None:
    r = _run(_CLEAN)
    assert r["applied"]
    assert r["before"] >= MIN_FAULTS_PER_CYCLE, r  # every cycle faults the blocks in again
    assert r["after"] <= 0.05 * r["before"], r


@pytest.mark.skipif(not GLIBC, reason="glibc malloc only")
@pytest.mark.parametrize("setting", [{"MALLOC_TRIM_THRESHOLD_": "131072"},
                                     {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=131072"}])
def test_the_users_setting_wins(setting: dict[str, str]) -> None:
    r = _run({**_CLEAN, **setting})
    assert not r["applied"]
    assert r["after"] >= MIN_FAULTS_PER_CYCLE, r  # glibc as the user set it, untouched


def test_thresholds_out_of_range_are_refused() -> None:
    from da4ad.runtime import retain_freed_memory

    with pytest.raises(ValueError, match="thresholds"):
        retain_freed_memory(trim_threshold_bytes=1 << 31)  # mallopt takes a C int
    with pytest.raises(ValueError, match="thresholds"):
        retain_freed_memory(mmap_threshold_bytes=0)
