"""analysis.allocator: glibc keeps freed temporaries, so batched numpy work stops re-faulting
its pages on every call."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc only")

FAULTS = """
import resource, numpy as np
from analysis.allocator import _done
from analysis.jacobian import PoseJacobian
from analysis.models import ModelSet
rng = np.random.default_rng(0)
fwd = PoseJacobian(ModelSet.published())
R, th, ph = rng.uniform(8, 30, 512), rng.uniform(-3, 3, 512), rng.uniform(-3, 3, 512)
for _ in range(3):
    fwd.evaluate(R, th, ph)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    fwd.evaluate(R, th, ph)
print(_done, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 20)
"""


def _run(env_extra: dict) -> tuple[str, float]:
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_TOP_PAD_"}
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", FAULTS], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0], float(out[1])


@glibc
def test_importing_analysis_stops_the_page_faults():
    on, faults_on = _run({})
    off, faults_off = _run({"MALLOC_TOP_PAD_": "0"})     # the user's setting wins: left alone
    assert (on, off) == ("True", "False")
    assert faults_off > 100                  # ~1,000 a call at M = 512 with glibc's defaults
    assert faults_on < faults_off / 5


def test_a_second_call_and_the_environment_are_respected(monkeypatch):
    from analysis import allocator

    assert allocator.keep_freed_memory() is False        # already done at import (or not glibc)
    monkeypatch.setattr(allocator, "_done", False)
    monkeypatch.setenv("MALLOC_TOP_PAD_", "131072")
    assert allocator.keep_freed_memory() is False


TRIM = """
import numpy as np
import analysis
from analysis.allocator import release_freed_memory

def rss():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmRSS")) / 1024

parts = [np.ones(8000) for _ in range(6000)]     # 64 KB each: heap, not mmap; 384 MB in all
del parts[:-1]                                   # the last one pins the heap's top
held = rss()
print(release_freed_memory(), held - rss())
"""


@glibc
def test_release_freed_memory_hands_the_heap_back():
    out = subprocess.run([sys.executable, "-c", TRIM], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == "True"
    assert float(out[1]) > 200            # MB given back of the ~384 MB freed
