"""The one union-find (feature tracks in reconstruct, track groups in model) against the
connected components of the same graph found by a plain search."""
import numpy as np

from vat.io import read_cloud_ply, write_cloud_ply
from vat.unionfind import UnionFind


def components(n, edges):
    adj = {i: set() for i in range(n)}
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    seen, out = set(), []
    for i in range(n):
        if i in seen:
            continue
        stack, comp = [i], set()
        while stack:
            j = stack.pop()
            if j not in comp:
                comp.add(j)
                stack.extend(adj[j] - comp)
        seen |= comp
        out.append(sorted(comp))
    return out


def test_union_find_gives_the_connected_components_rooted_at_their_smallest_member():
    rng = np.random.default_rng(0)
    for n, m in ((1, 0), (10, 4), (200, 150), (500, 700)):
        edges = [tuple(int(v) for v in rng.integers(0, n, 2)) for _ in range(m)]
        sets = UnionFind(n)
        for a, b in edges:
            root = sets.union(a, b)
            assert root == sets.find(a) == sets.find(b)
        groups = {}
        for i in range(n):
            groups.setdefault(int(sets.find(i)), []).append(i)
        assert sorted(groups.values()) == components(n, edges)
        assert all(root == min(g) for root, g in groups.items())


def test_cloud_ply_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(7, 3))
    rgb = rng.integers(0, 256, (7, 3)).astype(np.uint8)
    ids, err, ntr = np.arange(10, 17), rng.uniform(0, 2, 7), rng.integers(1, 4, 7)
    write_cloud_ply(tmp_path / "c.ply", xyz, rgb, ids, err, ntr)
    cl = read_cloud_ply(tmp_path / "c.ply")
    assert np.array_equal(cl["xyz"], xyz) and np.array_equal(cl["rgb"], rgb)
    assert np.array_equal(cl["point3D_id"], ids) and np.array_equal(cl["n_tracks"], ntr)
    assert np.allclose(cl["error"], err.astype(np.float32))
    write_cloud_ply(tmp_path / "empty.ply", np.empty((0, 3)), np.empty((0, 3)), [], [], [])
    assert read_cloud_ply(tmp_path / "empty.ply")["xyz"].shape == (0, 3)
