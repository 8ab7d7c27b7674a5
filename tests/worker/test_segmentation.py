from __future__ import annotations

import numpy as np

from worker.perception.cloud import Cloud
from worker.perception.segmentation import segment_tabletop


def test_two_boxes_on_a_table(rng):
    # a 1 m × 1 m table 1 m below the sensor (camera frame: z forward, y down), two boxes on it
    u, v = rng.uniform(-0.5, 0.5, (2, 40000))
    table = np.c_[u, np.full_like(u, 0.5), 1.0 + v * 0.5]
    boxes = []
    for cx in (-0.2, 0.2):
        p = rng.uniform(-0.03, 0.03, (3000, 3)) + [cx, 0.5 - 0.04, 1.0]
        boxes.append(p)
    pts = np.vstack([table] + boxes)
    cols = np.vstack([np.full((len(table), 3), 0.6), np.tile([1.0, 0, 0], (3000, 1)), np.tile([0, 0, 1.0], (3000, 1))])
    result = segment_tabletop(Cloud(pts, cols), min_cluster_points=100)
    assert len(result.segments) == 2
    np.testing.assert_allclose(abs(result.plane[1]), 1.0, atol=0.02)  # the plane normal is the y axis
    centres = sorted(s.centroid[0] for s in result.segments)
    np.testing.assert_allclose(centres, [-0.2, 0.2], atol=0.01)
    for s in result.segments:
        assert s.cloud.colors[:, 1].max() < 0.5  # no table points (grey) in the box segments
        assert np.all(s.bbox_max - s.bbox_min < 0.08)
