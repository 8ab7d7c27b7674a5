"""The recognition index: one-pass descriptor distances that agree with the per-pair definition,
and a shortlist that stays right and cheap with a hundred times the models (copies under new labels)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from worker.bench_index import with_copies
from worker.datasets import read_manifest
from worker.perception.builder import BuildConfig, ViewItem, build_models
from worker.perception.descriptor import DescriptorTable, describe, descriptor_distance
from worker.perception.io import read_cloud
from worker.perception.preprocess import prepare
from worker.perception.recognition import ModelIndex, build_index, recognize, shortlist


@pytest.fixture(scope="module")
def mosd_views():
    from tests.worker.conftest import REALDATA
    if not (REALDATA / "mosd_dev").exists():
        pytest.skip("shared/realdata is not available")
    entries = read_manifest(REALDATA / "mosd_dev")
    # two views of each object: the first models it, the second queries it
    by_label: dict[str, list] = {}
    for e in entries:
        by_label.setdefault(e.label, []).append(e)
    return {label: [read_cloud(e.path) for e in es[:2]] for label, es in sorted(by_label.items())}


@pytest.fixture(scope="module")
def mosd_index(mosd_views):
    items = [ViewItem(views[0], label, (), f"{label}_0") for label, views in mosd_views.items()]
    return build_index(build_models(items, None, BuildConfig(merge=False)).models)


def test_table_distances_equal_the_pairwise_definition(mosd_views):
    descs = [describe(prepare(v, 0.004).cloud) for views in mosd_views.values() for v in views]
    groups = [descs[:3], [], descs[3:4], descs[4:]]
    table = DescriptorTable(groups)
    for q in descs[:5]:
        rows = table.row_distances(q)
        np.testing.assert_allclose(rows, [descriptor_distance(q, d) for d in descs], atol=1e-6)  # sqrt of a rounding error near 0 is ~1e-8
        per_group = table.distances(q)
        expected = [min((descriptor_distance(q, d) for d in g), default=np.inf) for g in groups]
        np.testing.assert_allclose(per_group, expected, atol=1e-6)  # sqrt of a rounding error near 0 is ~1e-8


def test_empty_index_has_an_empty_shortlist():
    index = ModelIndex([], 0.004)
    q = describe(prepare(read_cloud(next(iter(read_manifest(_realdata() / "mosd_dev"))).path), 0.004).cloud)
    assert shortlist(q, index, 3) == []


def _realdata():
    from tests.worker.conftest import REALDATA
    if not (REALDATA / "mosd_dev").exists():
        pytest.skip("shared/realdata is not available")
    return REALDATA


def test_shortlist_matches_a_full_sort(mosd_index, mosd_views):
    for _label, views in mosd_views.items():
        q = describe(prepare(views[1], 0.004).cloud)
        full = sorted((min(descriptor_distance(q, d) for d in m.descriptors), m.model.model_id) for m in mosd_index.models)
        got = shortlist(q, mosd_index, 3)
        assert [m.model.model_id for _, m in got] == [mid for _, mid in full[:3]]
        assert [d for d, _ in got] == pytest.approx([d for d, _ in full[:3]])
        within = shortlist(q, mosd_index, 0, margin=0.05)
        assert [m.model.model_id for _, m in within] == [mid for d, mid in full if d <= full[0][0] + 0.05]


def test_copies_keep_the_answer_and_the_shortlist_cheap(mosd_index, mosd_views):
    big = with_copies(mosd_index, 100)
    assert len(big.models) == 100 * len(mosd_index.models)
    assert len(big.labels) == 100 * len(mosd_index.labels)
    label, views = "pringles_can", mosd_views["pringles_can"]
    answer = recognize(views[1], big, seed=0, max_distance=None)  # closed set: this is about the index's cost
    # the copies are the same model under new labels: the answer is the object or one of its copies
    assert answer.label.split("#")[0] == label
    assert answer.model_id in big.by_id
    q = describe(prepare(views[1], 0.004).cloud)
    t0 = time.perf_counter()
    for _ in range(20):
        shortlist(q, big, 3)
    per_query_ms = (time.perf_counter() - t0) / 20 * 1000
    # 700 models' descriptors in one pass: far below one registration (tens of ms), even on a loaded machine
    assert per_query_ms < 20, per_query_ms


def test_copies_need_a_positive_factor(mosd_index):
    with pytest.raises(ValueError, match="at least 1"):
        with_copies(mosd_index, 0)
    assert with_copies(mosd_index, 1) is not mosd_index
    assert [m.model.model_id for m in with_copies(mosd_index, 1).models] == [m.model.model_id for m in mosd_index.models]
