"""Byte-mutation fuzzing of every loader: a mutated file loads or raises omg's own error, within a memory cap.

A short, deterministic run for CI (``derandomize``); ``benchmarks/faults.py fuzz`` runs the same targets with
many more examples. Peak memory is checked per target (bounds lowered, see fuzz_targets.FUZZ_LIMITS).
"""

from __future__ import annotations

import resource
from pathlib import Path

import pytest
from fuzz_targets import TARGETS, check_one, fuzz_environment, mutate
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

MEMORY_CAP_MIB = 512
"""Peak RSS may grow by at most this much over one target's examples."""

WHERE = st.sampled_from(["head", "tail", "any"])
OPERATION = st.one_of(
    st.tuples(st.just("flip"), WHERE, st.integers(0, 2**20), st.integers(0, 7)),
    st.tuples(st.just("set"), WHERE, st.integers(0, 2**20), st.integers(0, 255)),
    st.tuples(st.just("truncate"), WHERE, st.integers(0, 2**20), st.none()),
    st.tuples(st.just("insert"), WHERE, st.integers(0, 2**20), st.binary(min_size=1, max_size=24)),
    st.tuples(st.just("delete"), WHERE, st.integers(0, 2**20), st.integers(1, 64)),
    st.tuples(st.just("digits"), WHERE, st.integers(0, 2**20),
              st.sampled_from([b"9" * 20, b"-1", b"1e308", b"nan", b"\xff\xfe", b'"', b"[", b"{"])),
)
MUTATIONS = st.lists(OPERATION, min_size=1, max_size=6)
EXAMPLES = 25


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_mutated_inputs_load_or_fail_with_an_omg_error(name, tmp_path_factory, rel_dataset):
    work = tmp_path_factory.mktemp(f"fuzz-{name}")
    path, load = TARGETS[name].setup(work, rel_dataset)
    seed = Path(path).read_bytes()
    load()  # the seed itself loads
    outcomes = {"ok": 0, "error": 0, "same": 0}

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(MUTATIONS)
    def fuzz(operations):
        outcomes[check_one(path, seed, load, mutate(seed, operations))] += 1

    before = _peak_mib()
    with fuzz_environment():
        fuzz()
    assert sum(outcomes.values()) >= EXAMPLES // 2
    assert _peak_mib() - before < MEMORY_CAP_MIB, f"{name}: peak RSS grew by {_peak_mib() - before:.0f} MiB"
