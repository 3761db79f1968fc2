"""Region mapping (thesis 4.3): two views with known correspondence, and the table T_R over N views."""

from __future__ import annotations

import numpy as np
import pytest

from supportmap.datasets.errors import ConfigError
from supportmap.datasets.native import read_sequence
from supportmap.multiview.mapping import map_two_views, region_cues
from supportmap.multiview.mapping_eval import mapping_scores, permute_labels
from supportmap.multiview.region_table import RegionTable, build_region_table

MIN_PX = 400  # objects this large in both views must be matched


@pytest.fixture(scope="module")
def seq(circular_scene):
    return read_sequence(circular_scene)


def counts(labels):
    ids, n = np.unique(labels, return_counts=True)
    return {int(i): int(c) for i, c in zip(ids, n) if i > 0}


def covisible(va, vb, tol=0.02):
    """Ground-truth co-visibility: pixels of each object of A that B sees at the same depth, same object."""
    mask = np.zeros_like(va.valid)
    mask[::2, ::2] = True
    pts = va.points(mask, world=True)
    lab = va.labels[mask & va.valid]
    cam = (pts - vb.pose[:3, 3]) @ vb.pose[:3, :3]
    k = vb.intrinsics
    z = np.maximum(cam[:, 2], 1e-6)
    u = np.rint(cam[:, 0] * k.fx / z + k.cx).astype(int)
    v = np.rint(cam[:, 1] * k.fy / z + k.cy).astype(int)
    ok = (cam[:, 2] > 0) & (u >= 0) & (u < vb.depth.shape[1]) & (v >= 0) & (v < vb.depth.shape[0])
    same = np.zeros(len(z), bool)
    same[ok] = (np.abs(vb.depth[v[ok], u[ok]] - z[ok]) < tol) & (vb.labels[v[ok], u[ok]] == lab[ok])
    return counts(np.where(same, lab, 0))


def split_region(local, lid, new_id):
    """Split region ``lid`` into left and right halves; the right half gets ``new_id``."""
    out = local.copy()
    rows, cols = np.nonzero(local == lid)
    right = cols > np.median(cols)
    out[rows[right], cols[right]] = new_id
    return out


@pytest.mark.parametrize("evidence", ["geometric", "both"])
def test_two_views_known_correspondence_new_omitted_split(seq, evidence):
    va, vb = seq.views[0], seq.views[1]
    ca, cb = counts(va.labels), counts(vb.labels)
    both = covisible(va, vb)
    common = sorted(g for g in ca if ca[g] >= MIN_PX and cb.get(g, 0) >= MIN_PX and both.get(g, 0) >= 60)
    assert len(common) >= 6
    props = [g for g in common if g >= 10]  # generator ids: props after room and furniture
    omitted, new, split = props[0], props[1], props[2]
    truth_a = np.where(va.labels == new, 0, va.labels)        # `new` only appears in B
    truth_b = np.where(vb.labels == omitted, 0, vb.labels)    # `omitted` disappears in B
    la, map_a = permute_labels(truth_a, seed=1)
    lb, map_b = permute_labels(truth_b, seed=2)
    inv_a = {g: l for l, g in map_a.items()}
    inv_b = {g: l for l, g in map_b.items()}
    extra = max(map_b) + 1
    lb = split_region(lb, inv_b[split], extra)
    map_b[extra] = split

    m = map_two_views(va, la, vb, lb, evidence=evidence)
    for i, j in m.pairs:  # nothing matched to a different object
        assert map_a[i] == map_b[j], (i, j)
    for g in common:
        if g in (omitted, new):
            continue
        assert inv_b[g] in m.b_of(inv_a[g]), f"object {g} not matched"
    assert sorted(m.b_of(inv_a[split])) == sorted([inv_b[split], extra])  # both halves of the split
    assert inv_a[omitted] in m.omitted
    assert inv_b[new] in m.new


def test_table_over_six_views_meets_targets(seq, tmp_path):
    truth = [v.labels for v in seq.views]
    local = [permute_labels(t, seed=10 + i)[0] for i, t in enumerate(truth)]
    table = build_region_table(seq.views, local, circular=True, evidence="geometric")
    scores = mapping_scores(table, truth, local)
    # measured 1.0 / 1.0 over 19 objects: 0.95 already takes every one of them
    assert scores["n_objects"] >= 18 and scores["unique_rate"] >= 0.95 and scores["purity"] >= 0.99, scores
    # relabelled images agree with one consistent truth -> global map
    pairs = set()
    for v, (t, l) in enumerate(zip(truth, local)):
        g = table.relabel(v, l)
        big = {k for k, c in counts(t).items() if c >= MIN_PX}
        sel = np.isin(t, list(big))
        pairs |= set(map(tuple, np.unique(np.stack([t[sel], g[sel]], axis=1), axis=0)))
    truth_to_g = {}
    for t, g in pairs:
        truth_to_g.setdefault(t, set()).add(g)
    assert all(len(gs) == 1 and 0 not in gs for gs in truth_to_g.values()), truth_to_g
    back = RegionTable.from_csv(table.to_csv(tmp_path / "region_table.csv"))
    assert np.array_equal(back.table, table.table)


def test_circular_cross_check_and_reappearing_object(seq):
    truth = [v.labels for v in seq.views]
    seen_all = [g for g in counts(truth[0]) if g >= 10 and all(counts(t).get(g, 0) >= MIN_PX for t in truth)]
    x = seen_all[0]
    # x hidden in views 1-4: only the last -> first cross-check links views 5 and 0
    hidden = [np.where(t == x, 0, t) if 1 <= i <= 4 else t for i, t in enumerate(truth)]
    local = [permute_labels(t, seed=20 + i)[0] for i, t in enumerate(hidden)]

    def n_ids(table):
        return len({table.global_of(v, int(np.bincount(local[v][truth[v] == x]).argmax())) for v in (0, 5)})

    assert n_ids(build_region_table(seq.views, local, circular=True, evidence="geometric", nonadjacent=False)) == 1
    assert n_ids(build_region_table(seq.views, local, circular=False, evidence="geometric", nonadjacent=False)) == 2
    # x hidden in views 2-3 of an open sequence: found again by comparing non-adjacent views
    hidden = [np.where(t == x, 0, t) if i in (2, 3) else t for i, t in enumerate(truth)]
    local = [permute_labels(t, seed=30 + i)[0] for i, t in enumerate(hidden)]
    table = build_region_table(seq.views, local, circular=False, evidence="geometric")
    ids = {table.global_of(v, int(np.bincount(local[v][truth[v] == x]).argmax())) for v in (0, 1, 4, 5)}
    assert len(ids) == 1 and 0 not in ids


def test_bad_arguments_raise(seq):
    v = seq.views[0]
    with pytest.raises(ConfigError, match="evidence"):
        map_two_views(v, v.labels, v, v.labels, evidence="colour")
    with pytest.raises(ConfigError, match="label image"):
        region_cues(v, v.labels[:10], "geometric")
    with pytest.raises(ConfigError):
        build_region_table(seq.views, [v.labels], circular=True)


def test_region_without_depth_with_the_highest_id(seq):
    import dataclasses

    views, labels = list(seq.views[:3]), [permute_labels(v.labels, seed=40 + i)[0] for i, v in enumerate(seq.views[:3])]
    # view 1 gets an extra region (the highest local id) where the depth camera read nothing
    depth = views[1].depth.copy()
    depth[:4, :4] = 0.0
    top = int(labels[1].max()) + 1
    labels[1] = labels[1].copy()
    labels[1][:4, :4] = top
    views[1] = dataclasses.replace(views[1], depth=depth)
    table = build_region_table(views, labels, evidence="geometric")
    g = table.global_of(1, top)
    assert g > 0 and table.views_of(g) == [1]  # kept as its own region, seen by view 1 only


def test_sliver_seen_in_one_view_joins_its_object(seq):
    truth = [v.labels for v in seq.views]
    x = next(g for g in sorted(counts(truth[0]), key=lambda g: -counts(truth[0])[g])
             if g >= 10 and all(counts(t).get(g, 0) >= MIN_PX for t in truth))
    # in view 3 only a 9x9 patch of x is left (the rest hidden): too little evidence for pairwise mapping
    rows, cols = np.nonzero(truth[3] == x)
    r0, c0 = int(np.median(rows)), int(np.median(cols))
    keep = (np.abs(rows - r0) <= 4) & (np.abs(cols - c0) <= 4)
    sliver = truth[3].copy()
    sliver[rows[~keep], cols[~keep]] = 0
    local = [permute_labels(sliver if i == 3 else t, seed=50 + i)[0] for i, t in enumerate(truth)]
    lid = int(np.bincount(local[3][sliver == x]).argmax())

    def gid(table, v):
        return table.global_of(v, lid if v == 3 else int(np.bincount(local[v][truth[v] == x]).argmax()))

    # min_points above the patch evidence, voxel-overlap pass off: only the orphan pass can link it
    off = build_region_table(seq.views, local, evidence="geometric", min_points=40, min_overlap=1.01, orphan_gap=0.0,
                             covisible=False)
    on = build_region_table(seq.views, local, evidence="geometric", min_points=40, min_overlap=1.01, covisible=False)
    assert gid(off, 3) != gid(off, 2)
    assert gid(on, 3) == gid(on, 2) == gid(on, 4)


def _gid_of(table, local, truth, v, x):
    """Global id of the local region covering most of object ``x`` in view ``v``."""
    return table.global_of(v, int(np.bincount(local[v][truth[v] == x]).argmax()))


def _prop_in_all_views(truth):
    return next(g for g in sorted(counts(truth[0]), key=lambda g: -counts(truth[0])[g])
                if g >= 10 and all(counts(t).get(g, 0) >= MIN_PX for t in truth))


def test_region_without_depth_joins_its_object(seq):
    import dataclasses

    truth = [v.labels for v in seq.views]
    x = _prop_in_all_views(truth)
    # view 3 reads no depth on x (a thin or dark object): only the front-most points of the
    # other views, projected onto x's pixels, can say which object it is
    views = list(seq.views)
    views[3] = dataclasses.replace(views[3], depth=np.where(truth[3] == x, 0.0, views[3].depth).astype(np.float32))
    local = [permute_labels(t, seed=60 + i)[0] for i, t in enumerate(truth)]
    off = build_region_table(views, local, circular=True, covisible=False)
    on = build_region_table(views, local, circular=True)
    assert _gid_of(off, local, truth, 3, x) != _gid_of(off, local, truth, 2, x)
    assert len({_gid_of(on, local, truth, v, x) for v in range(len(views))}) == 1
    assert mapping_scores(on, truth, local)["purity"] >= 0.99


def test_covisible_pass_links_what_adjacent_views_miss(seq):
    truth = [v.labels for v in seq.views]
    x = _prop_in_all_views(truth)
    rows, cols = np.nonzero(truth[3] == x)
    r0, c0 = int(np.median(rows)), int(np.median(cols))
    keep = (np.abs(rows - r0) <= 4) & (np.abs(cols - c0) <= 4)
    sliver = truth[3].copy()
    sliver[rows[~keep], cols[~keep]] = 0
    local = [permute_labels(sliver if i == 3 else t, seed=70 + i)[0] for i, t in enumerate(truth)]
    lid = int(np.bincount(local[3][sliver == x]).argmax())
    # pairwise evidence too weak (min_points), voxel, reappearance and orphan passes off
    kw = dict(circular=True, min_points=40, min_overlap=1.01, max_gap=0.0, orphan_gap=0.0)
    off = build_region_table(seq.views, local, covisible=False, **kw)
    on = build_region_table(seq.views, local, covisible_points=10, **kw)
    assert off.global_of(3, lid) != _gid_of(off, local, truth, 2, x)
    assert on.global_of(3, lid) == _gid_of(on, local, truth, 2, x) == _gid_of(on, local, truth, 4, x)


@pytest.mark.parametrize("metres,degrees", [(0.005, 1.0)])
def test_table_tolerates_small_registration_error(seq, metres, degrees):
    import dataclasses
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("bench_mapping", Path(__file__).parents[1] / "tools/bench_mapping.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rng = np.random.default_rng(5)
    views = [seq.views[0]] + [dataclasses.replace(v, pose=bench.perturb(v.pose, rng, metres, degrees))
                              for v in seq.views[1:]]
    truth = [v.labels for v in seq.views]
    local = [permute_labels(t, seed=80 + i)[0] for i, t in enumerate(truth)]
    scores = mapping_scores(build_region_table(views, local, circular=True), truth, local)
    # measured 1.0 / 1.0 over 19 objects (as without the error)
    assert scores["n_objects"] >= 18 and scores["unique_rate"] >= 0.95 and scores["purity"] >= 0.99, scores


def test_region_neighbours_of_a_small_image():
    from supportmap.multiview.mapping import region_neighbours

    labels = np.array([[1, 1, 2, 0], [3, 0, 2, 4], [3, 3, 0, 4]], dtype=np.int32)
    assert region_neighbours(labels) == {(1, 2), (1, 3), (2, 4)}


def test_image_shift_recovers_a_known_offset_and_batches_agree(seq):
    from supportmap.multiview.mapping import image_shift, image_shifts, project

    v = seq.views[0]
    cues = region_cues(v, v.labels, "geometric")
    u, r, z = project(cues.points, v.pose, v.intrinsics)
    assert image_shift(u, r, z, v.depth, 0.02, 12) == (0, 0)
    moved = np.roll(v.depth, (3, -7), axis=(0, 1))  # content moves 7 px left, 3 px down
    assert image_shift(u, r, z, moved, 0.02, 12) == (-7, 3)
    # float64 depth takes the direct test instead of the float32 bounds: same answer
    assert image_shift(u, r, z, moved.astype(np.float64), 0.02, 12) == (-7, 3)
    assert image_shift(u, r, z, np.roll(v.depth, (2, 6), axis=(0, 1)), 0.02, 12) == (6, 2)
    half = (u[::2], r[::2], z[::2])
    empty = (u[:0], r[:0], z[:0])
    batch = image_shifts([(u, r, z), half, empty], moved, 0.02, 12)
    assert batch == [(-7, 3), image_shift(*half, moved, 0.02, 12), (0, 0)]


def test_float32_agreement_bounds_match_the_float64_test():
    from supportmap.multiview.mapping import _agreement_bounds

    rng = np.random.default_rng(3)
    z = rng.uniform(0.3, 6.0, size=(4, 500))
    slack = 0.02 + 0.01 * z
    slack[0, :7] = -1.0  # padding rows pass nothing
    lo, hi = _agreement_bounds(z, slack)
    for edge in (lo, hi, (z - slack).astype(np.float32), (z + slack).astype(np.float32), z.astype(np.float32)):
        for steps in range(-3, 4):
            d = edge.astype(np.float32)
            for _ in range(abs(steps)):
                d = np.nextafter(d, np.float32(np.inf if steps > 0 else -np.inf))
            direct = np.abs(d.astype(np.float64) - z) < slack
            assert np.array_equal((d >= lo) & (d <= hi), direct)


def test_percentile_rows_equal_numpy():
    from supportmap.multiview.reappear import _FAR, _percentile_rows

    rng = np.random.default_rng(4)
    for n in (1, 2, 3, 10, 11, 12, 57, 300):
        d = rng.random((3, n)) ** 3
        d[:, ::5] = _FAR
        # to rounding: numpy's interpolation is its own arithmetic
        np.testing.assert_allclose(_percentile_rows(d.copy(), 10), np.percentile(d, 10, axis=1), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(_percentile_rows(d.copy(), 50), np.median(d, axis=1), rtol=1e-12, atol=1e-15)


def test_region_gaps_exact_within_reach():
    from scipy.spatial.distance import cdist

    from supportmap.multiview.reappear import RegionClouds

    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 0.5, size=(400, 3))
    clouds = RegionClouds([({1: pts}, {1: np.stack([pts.min(axis=0), pts.max(axis=0)])})])
    q = rng.uniform(-0.2, 0.7, size=(200, 3))
    truth = cdist(q, pts).min(axis=1)
    got = clouds.gaps((0, 1), q, 0.05)
    near, far = truth < 0.05 - 1e-9, truth > 0.05 + 1e-9  # none within rounding of the reach
    assert near.sum() > 20 and far.sum() > 20 and near.sum() + far.sum() == len(q)
    # the k-d tree's distances and cdist's agree to rounding (two ways of summing the squares)
    np.testing.assert_allclose(got[near], truth[near], rtol=1e-12, atol=1e-15)
    assert np.isinf(got[far]).all()
    assert clouds.within(np.array([[0.6, 0.6, 0.6], [0.7, 0.7, 0.7]]), 0.05) == set()
    assert clouds.within(np.array([[0.52, 0.1, 0.1], [0.6, 0.2, 0.2]]), 0.05) == {(0, 1)}


def test_helper_thread_gives_the_same_table(seq):
    truth = [v.labels for v in seq.views]
    local = [permute_labels(t, seed=90 + i)[0] for i, t in enumerate(truth)]
    one = build_region_table(seq.views, local, circular=True, workers=1)
    two = build_region_table(seq.views, local, circular=True, workers=2)
    assert one.n_global >= 8
    assert np.array_equal(one.table, two.table) and one.aliases == two.aliases and one.log == two.log
