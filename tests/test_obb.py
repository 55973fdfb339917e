"""Upright OBBs: exact IoU against scipy's half-space intersection, fitting, instance boxes."""
import math

import numpy as np
import pytest
import torch
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

from perception.backproject import backproject
from perception.instances import (
    detection_boxes,
    detection_boxes_from_depth,
    gather_instance_points,
    remove_outliers,
)
from perception.obb import (
    _footprint_parts_np,
    _iou_of_parts_np,
    canonical_yaw,
    fit_upright_obb,
    footprint_intersection,
    iou_3d,
    masked_quantile,
    pairwise_iou_3d,
)
from perception.types import FLOOR_GROUP, OBJECT, TARGET, Detections


def _halfspaces(box):
    """[6, 4]: the box as scipy half-spaces ``n . x + b <= 0``."""
    c, s = math.cos(box[6]), math.sin(box[6])
    rows = []
    for axis, half in zip(((c, s, 0.0), (-s, c, 0.0), (0.0, 0.0, 1.0)), box[3:6] / 2):
        n = np.array(axis)
        offset = n @ box[:3]
        rows += [np.append(n, -(offset + half)), np.append(-n, offset - half)]
    return np.array(rows)


def _reference_iou(a, b):
    """IoU from the volume of the polytope both boxes' half-spaces bound (scipy, float64)."""
    hs = np.vstack([_halfspaces(a), _halfspaces(b)])
    normals, offsets = hs[:, :3], hs[:, 3]
    # Chebyshev centre: the deepest interior point, needed by HalfspaceIntersection
    lp = linprog(np.array([0, 0, 0, -1.0]),
                 A_ub=np.hstack([normals, np.linalg.norm(normals, axis=1, keepdims=True)]),
                 b_ub=-offsets, bounds=[(None, None)] * 3 + [(0, None)])
    inter = 0.0
    if lp.status == 0 and lp.x[3] > 1e-9:  # infeasible: the boxes are apart
        inter = ConvexHull(HalfspaceIntersection(hs, lp.x[:3]).intersections).volume
    return inter / (np.prod(a[3:6]) + np.prod(b[3:6]) - inter)


def _random_boxes(rng, n, spread=0.6):
    center = np.column_stack([rng.uniform(-spread, spread, (n, 2)), rng.uniform(0, 0.3, n)])
    return np.column_stack([center, rng.uniform(0.2, 2.0, (n, 3)), rng.uniform(-np.pi, np.pi, n)])


def test_iou_matches_an_independent_polytope_volume():
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 80), _random_boxes(rng, 80)
    b[:20, 6] = a[:20, 6]  # parallel edges
    b[20:30, 6] = a[20:30, 6] + np.pi / 2
    got = iou_3d(torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32))
    want = np.array([_reference_iou(x, y) for x, y in zip(a, b)])
    assert (want > 0.05).sum() > 40
    np.testing.assert_allclose(got.numpy(), want, atol=2e-5)


def test_iou_special_cases():
    box = torch.tensor([1.0, -2.0, 0.5, 2.0, 1.0, 1.0, 0.3])
    quarter = torch.tensor([1.0, -2.0, 0.5, 1.0, 2.0, 1.0, 0.3 + math.pi / 2])
    far = box + torch.tensor([5.0, 0, 0, 0, 0, 0, 0])
    above = box + torch.tensor([0, 0, 1.0, 0, 0, 0, 0])  # touching faces
    inner = torch.tensor([1.0, -2.0, 0.5, 1.0, 0.5, 0.5, 0.3])
    got = iou_3d(box.expand(5, 7), torch.stack([box, quarter, far, above, inner]))
    np.testing.assert_allclose(got.numpy(), [1.0, 1.0, 0.0, 0.0, 0.125], atol=1e-6)
    flat = torch.tensor([0.0, 0, 0, 1.0, 1.0, 0.0, 0.0])
    assert iou_3d(flat, flat) == 0
    assert footprint_intersection(flat, flat) == pytest.approx(1.0, abs=1e-6)


def test_pairwise_equals_elementwise():
    """Also where the circumcircle screen skips pairs (spread boxes: some apart, some not)."""
    rng = np.random.default_rng(1)
    a = torch.tensor(_random_boxes(rng, 12, spread=2.0).reshape(2, 6, 7), dtype=torch.float32)
    b = torch.tensor(_random_boxes(rng, 16, spread=2.0).reshape(2, 8, 7), dtype=torch.float32)
    got = pairwise_iou_3d(a, b)
    want = iou_3d(a[:, :, None], b[:, None, :])
    assert got.shape == (2, 6, 8) and 0 < (want > 0).float().mean() < 0.8
    torch.testing.assert_close(got, want, rtol=0, atol=1e-7)


def test_pairwise_mask_limits_the_exact_pairs_and_numpy_twin_agrees():
    rng = np.random.default_rng(2)
    a = torch.tensor(_random_boxes(rng, 12, spread=1.0).reshape(2, 6, 7), dtype=torch.float32)
    b = torch.tensor(_random_boxes(rng, 16, spread=1.0).reshape(2, 8, 7), dtype=torch.float32)
    mask = torch.tensor(rng.random((2, 6, 8)) < 0.5)
    full = pairwise_iou_3d(a, b)
    torch.testing.assert_close(pairwise_iou_3d(a, b, mask=mask), torch.where(mask, full, 0.0),
                               rtol=0, atol=0)
    # the numpy twin the GSSL's frame loop runs: the same values (special cases included)
    pairs = torch.cat([a.reshape(-1, 7)[:8], b.reshape(-1, 7)[:8]])
    other = torch.cat([b.reshape(-1, 7)[:8], b.reshape(-1, 7)[:8]])  # 8 identical pairs
    other[0, 6] += math.pi / 2  # a quarter turn: parallel edges
    want = iou_3d(pairs, other).numpy()
    got = _iou_of_parts_np(_footprint_parts_np(pairs.numpy()), _footprint_parts_np(other.numpy()),
                           np.dtype(np.float32))
    assert got.dtype == np.float32 and (want > 0).sum() >= 8
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_masked_quantile_by_selection_equals_a_sort():
    """The selection (``kthvalue``) picks what the sort picks: ties, empty and full rows, and a
    mask broadcast over several rows of values."""
    gen = torch.Generator().manual_seed(3)
    for trial in range(60):
        rows, P = int(torch.randint(1, 30, (1,), generator=gen)), int(
            torch.randint(1, 300, (1,), generator=gen))
        values = (torch.randint(-4, 4, (rows, 3, P), generator=gen).float() if trial % 2
                  else torch.randn(rows, 3, P, generator=gen))
        mask = torch.rand(rows, 1, P, generator=gen) < torch.rand(rows, 1, 1, generator=gen)
        mask[0] = trial % 3 == 0
        for q in (0.0, 0.01, 0.5, 0.99, 1.0):
            ordered = torch.sort(torch.where(mask, values, torch.inf), dim=-1).values
            count = mask.sum(-1).expand(rows, 3)
            rank = torch.round(q * (count - 1).clamp(min=0).float()).long()
            want = torch.where(count > 0, ordered.gather(-1, rank[..., None])[..., 0], 0.0)
            assert torch.equal(masked_quantile(values, mask, q), want), (trial, q)


def _surface_points(rng, box, count):
    """f64[count, 3] uniform on the box's six faces."""
    size = box[3:6]
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
    face = rng.choice(6, count, p=areas / areas.sum())
    local = rng.uniform(-0.5, 0.5, (count, 3))
    axis = face // 2
    local[np.arange(count), axis] = np.where(face % 2 == 0, -0.5, 0.5)
    local *= size
    c, s = math.cos(box[6]), math.sin(box[6])
    world = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    return world + box[:3]


def _canonical_np(box):
    """The box with yaw in [-pi/4, pi/4) (numpy, independent of the torch helper)."""
    k = math.floor((box[6] + math.pi / 4) / (math.pi / 2))
    out = box.copy()
    out[6] -= k * math.pi / 2
    if k % 2:
        out[[3, 4]] = out[[4, 3]]
    return out


def test_fit_recovers_random_boxes_from_surface_points():
    rng = np.random.default_rng(2)
    boxes, clouds, masks = [], [], []
    while len(boxes) < 24:
        box = np.concatenate([rng.uniform(-3, 3, 2), [rng.uniform(0.2, 1)],
                              rng.uniform(0.3, 2.0, 3), [rng.uniform(-np.pi, np.pi)]])
        if abs(_canonical_np(box)[6]) > math.pi / 4 - 0.02:
            continue  # a quarter turn away from the other canonical form
        count = rng.integers(300, 600)
        cloud = np.full((600, 3), 1e3)  # padding, masked out
        cloud[:count] = _surface_points(rng, box, count)
        boxes.append(_canonical_np(box))
        clouds.append(cloud)
        masks.append(np.arange(600) < count)
    center, size, yaw = fit_upright_obb(torch.tensor(np.array(clouds), dtype=torch.float32),
                                        torch.tensor(np.array(masks)))
    want = np.array(boxes)
    np.testing.assert_allclose(center.numpy(), want[:, :3], atol=2e-3)
    np.testing.assert_allclose(size.numpy(), want[:, 3:6], atol=2e-3)
    np.testing.assert_allclose(yaw.numpy(), want[:, 6], atol=2e-3)


def test_fit_of_an_empty_cluster_is_zero_and_canonical_yaw_swaps():
    center, size, yaw = fit_upright_obb(torch.zeros(2, 5, 3), torch.zeros(2, 5, dtype=torch.bool))
    assert not center.any() and not size.any() and not yaw.any()
    yaw, size = canonical_yaw(torch.tensor([0.1 + math.pi / 2, -0.1 - math.pi]),
                              torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(yaw.numpy(), [0.1, -0.1], atol=1e-6)
    np.testing.assert_allclose(size.numpy(), [[2.0, 1.0, 3.0], [1.0, 2.0, 3.0]])


def test_masked_quantile():
    values = torch.tensor([[5.0, 1.0, 3.0, 100.0], [2.0, 0.0, 0.0, 0.0]])
    mask = torch.tensor([[True, True, True, False], [False, False, False, False]])
    np.testing.assert_allclose(masked_quantile(values, mask, 0.5).numpy(), [3.0, 0.0])
    np.testing.assert_allclose(masked_quantile(values, mask, 1.0).numpy(), [5.0, 0.0])


def test_outlier_filter_keeps_the_object_and_drops_flying_points():
    rng = np.random.default_rng(3)
    clouds, masks, boxes, inliers = [], [], [], []
    for _ in range(8):
        box = np.concatenate([rng.uniform(-3, 3, 2), [0.5], rng.uniform(0.3, 1.2, 3),
                              [rng.uniform(-0.7, 0.7)]])
        cloud = _surface_points(rng, box, 400)
        direction = rng.normal(size=(30, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        cloud[:30] = box[:3] + direction * rng.uniform(2.5, 4.0, (30, 1))  # flying pixels
        clouds.append(cloud)
        masks.append(np.ones(400, bool))
        boxes.append(_canonical_np(box))
        inliers.append(np.arange(400) >= 30)
    cloud = torch.tensor(np.array(clouds), dtype=torch.float32)
    kept = remove_outliers(cloud, torch.tensor(np.array(masks)))
    np.testing.assert_array_equal(kept.numpy(), np.array(inliers))
    center, size, yaw = fit_upright_obb(cloud, kept)
    want = np.array(boxes)
    np.testing.assert_allclose(center.numpy(), want[:, :3], atol=5e-3)
    np.testing.assert_allclose(size.numpy(), want[:, 3:6], atol=1e-2)


def _frame_with_detections():
    """One frame, 40 x 60 pixels: a target box, an object box touching it, a floor mask, a
    detection too small to fit, flying pixels and pixels without depth."""
    rng = np.random.default_rng(4)
    h, w = 40, 60
    target = np.array([1.0, 0.0, 0.5, 0.8, 0.6, 1.0, 0.2])
    obstacle = np.array([1.0, 0.8, 0.4, 0.8, 1.0, 0.8, 0.2])  # shares a face with the target
    points = np.full((h * w, 3), 7.0)
    segment = np.zeros(h * w, np.int64)
    valid = np.ones(h * w, bool)
    points[:600] = _surface_points(rng, target, 600)
    points[:15] = target[:3] + np.array([3.0, 0.0, 0.0])  # flying pixels, valid depth
    valid[15:40] = False
    points[15:40] = 1e4  # no depth: must be ignored
    segment[:600] = 1
    points[600:1200] = _surface_points(rng, obstacle, 600)
    segment[600:1200] = 2
    points[1200:1800, 2] = 0.0
    segment[1200:1800] = 3
    segment[1800:1805] = 4
    det = Detections(
        segment=torch.tensor(segment.reshape(1, 1, h, w)),
        category=torch.tensor([[[0, 5, 9, 1, 12]]]),
        group=torch.tensor([[[0, TARGET, OBJECT, FLOOR_GROUP, OBJECT]]]),
        score=torch.tensor([[[0.0, 0.9, 0.8, 0.7, 0.6]]]),
        floor=torch.tensor(segment.reshape(1, 1, h, w) == 3),
    )
    pts = torch.tensor(points.reshape(1, 1, h, w, 3), dtype=torch.float32)
    return pts, torch.tensor(valid.reshape(1, 1, h, w)), det, target, obstacle


def test_detection_boxes_fit_each_mask_apart():
    points, valid, det, target, obstacle = _frame_with_detections()
    boxes = detection_boxes(points, valid, det, max_points=1024)
    assert boxes.center.shape == (1, 1, 5, 3) and boxes.packed().shape == (1, 1, 5, 7)
    np.testing.assert_array_equal(boxes.valid[0, 0].numpy(), [False, True, True, False, False])
    np.testing.assert_array_equal(boxes.pixels[0, 0].numpy(), [0, 575, 600, 0, 0])
    for slot, box in ((1, target), (2, obstacle)):
        np.testing.assert_allclose(boxes.packed()[0, 0, slot].numpy(), _canonical_np(box),
                                   atol=2e-3)
    assert not boxes.center[0, 0, [0, 3, 4]].any()
    assert boxes.category[0, 0, 2] == 9 and boxes.group[0, 0, 1] == TARGET


def test_gather_subsamples_evenly_in_raster_order():
    points, valid, det, *_ = _frame_with_detections()
    pts, mask, pixels = gather_instance_points(points, valid, det.segment, det.group, 64)
    assert pts.shape == (1, 1, 4, 64, 3)
    np.testing.assert_array_equal(mask.sum(-1)[0, 0].numpy(), [64, 64, 0, 5])
    np.testing.assert_array_equal(pixels[0, 0].numpy(), [575, 600, 0, 5])
    flat = points.reshape(-1, 3)
    # detection 2's pixels are 600..1199: 64 of them at strides of 600 / 64
    want = flat[600 + torch.arange(64) * 600 // 64]
    np.testing.assert_array_equal(pts[0, 0, 1].numpy(), want.numpy())
    assert not (pts[0, 0, 0][mask[0, 0, 0]] > 1e3).any()  # no pixel without depth


def test_detection_boxes_from_depth_equal_those_of_the_points():
    """The boxes from the depth (only the chosen pixels back-projected) are those of
    ``detection_boxes`` on every pixel's point, to the last bit; a missing frame has none."""
    rng = np.random.default_rng(5)
    B, T, h, w = 2, 3, 30, 40
    K = torch.tensor([[30.0, 0.0, 19.5], [0.0, 30.0, 14.5], [0.0, 0.0, 1.0]]).expand(B, T, 3, 3)
    pose = torch.eye(4).repeat(B, T, 1, 1)
    pose[..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # looking along +x
    pose[..., :3, 3] = torch.tensor(rng.normal(0, 0.3, (B, T, 3)), dtype=torch.float32)
    depth = torch.tensor(rng.uniform(1.0, 4.0, (B, T, h, w)), dtype=torch.float32)
    depth[0, 0, :2] = math.nan
    depth[1, 1, 5:9] = 20.0  # out of range
    segment = torch.tensor(rng.integers(0, 5, (B, T, h, w)))
    segment[..., :10, :] = torch.where(segment[..., :10, :] > 0, 4, 0)  # one large mask
    group = torch.tensor([0, TARGET, OBJECT, FLOOR_GROUP, OBJECT]).expand(B, T, 5)
    det = Detections(segment=segment, category=torch.arange(5).expand(B, T, 5), group=group,
                     score=torch.full((B, T, 5), 0.8), floor=segment == 3)
    frame_valid = torch.tensor([[True, True, True], [True, False, True]])
    points, valid = backproject(depth, K, pose)
    valid &= frame_valid[:, :, None, None]
    want = detection_boxes(points, valid, det, max_points=64)
    got = detection_boxes_from_depth(depth, K, pose, det, frame_valid=frame_valid, max_points=64)
    assert want.valid[:, :, 1:].any() and not want.valid[1, 1].any()
    for field in ("center", "size", "yaw", "pixels", "valid"):
        assert torch.equal(getattr(want, field), getattr(got, field)), field


def _gather_reference(points, valid, segment, group, max_points):
    """``gather_instance_points`` as first written: a stable sort of every frame's pixels."""
    b, t, h, w = segment.shape
    slots, frames, area = group.shape[-1], b * t, h * w
    seg = segment.reshape(frames, area)
    pixel_group = group.reshape(frames, slots).gather(1, seg)
    seg = torch.where(valid.reshape(frames, area) & (pixel_group != FLOOR_GROUP), seg, 0)
    counts = torch.zeros(frames, slots, dtype=torch.long).scatter_add_(1, seg, torch.ones_like(seg))
    order = torch.argsort(seg, dim=1, stable=True)
    start = (counts.cumsum(1) - counts)[:, 1:, None]
    n = counts[:, 1:, None]
    k = torch.arange(max_points)
    index = (start + torch.where(n > max_points, k * n // max_points, k)).clamp(max=area - 1)
    pixel = order.gather(1, index.reshape(frames, -1))
    gathered = points.reshape(frames, area, 3).gather(1, pixel[..., None].expand(-1, -1, 3))
    shape = (b, t, slots - 1, max_points)
    return gathered.reshape(*shape, 3), (k < n).reshape(shape), counts[:, 1:].reshape(b, t, -1)


def test_gather_equals_a_sort_of_every_pixel():
    rng = np.random.default_rng(6)
    B, T, h, w, D = 2, 4, 20, 30, 6
    points = torch.tensor(rng.normal(size=(B, T, h, w, 3)), dtype=torch.float32)
    valid = torch.tensor(rng.random((B, T, h, w)) < 0.9)
    segment = torch.tensor(rng.integers(0, D + 1, (B, T, h, w)))
    segment[0, 0, :12] = 2  # a mask larger than max_points
    group = torch.tensor(rng.choice([TARGET, OBJECT, FLOOR_GROUP], (B, T, D + 1)))
    for max_points in (16, 400):
        want = _gather_reference(points, valid, segment, group, max_points)
        got = gather_instance_points(points, valid, segment, group, max_points)
        assert torch.equal(want[1], got[1]) and torch.equal(want[2], got[2])
        assert torch.equal(want[0][want[1]], got[0][got[1]])
