"""da4ad.runtime: with the malloc thresholds raised, a freed 48 MB block is reused instead of being
mapped and faulted in again (counted as minor page faults in a fresh interpreter)."""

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
        a = np.empty(48 << 20, np.uint8)  # above glibc's largest dynamic mmap threshold (32 MB)
        a[::4096] = 1  # touch every page
        del a
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 5

before = faults_per_cycle()
applied = retain_freed_memory()
faults_per_cycle()  # the first block after the change still has to be faulted in once
after = faults_per_cycle()
print(json.dumps({"before": before, "after": after, "applied": applied}))
"""


HUGE_PAGES = 48 // 2


def _run(env: dict[str, str] | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True, env=env)
    return json.loads(out.stdout)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")
def test_freed_memory_is_reused_instead_of_faulted_in_again() -> None:
    r = _run()
    assert r["applied"]
    # every cycle maps and faults in the whole block: at least once per 2 MB page (numpy asks for
    # transparent huge pages on large arrays; 4 KB pages give 12288 faults)
    assert r["before"] >= HUGE_PAGES, r
    assert r["after"] <= 0.05 * r["before"], r


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc malloc only")
def test_the_environment_wins() -> None:
    r = _run({**os.environ, "MALLOC_TRIM_THRESHOLD_": "131072"})
    assert not r["applied"]
    assert r["after"] >= HUGE_PAGES, r  # glibc's own behaviour, untouched
