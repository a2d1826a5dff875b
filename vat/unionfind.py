"""Disjoint sets (union-find) over the integers 0 .. n - 1: which items a set of pairwise
links joins into one group.  Used for the feature tracks of ``reconstruct`` (matches
joined across images) and the track groups of ``model`` (tracks showing one container)."""
from __future__ import annotations

import numpy as np


class UnionFind:
    """Path-compressing union-find; a set's root is its smallest member."""

    def __init__(self, n: int):
        self.p = np.arange(n)

    def find(self, a):
        """The root of ``a``'s set."""
        p = self.p
        root = a
        while p[root] != root:
            root = p[root]
        while p[a] != root:
            p[a], a = root, p[a]
        return root

    def union(self, a, b):
        """Joins the sets of ``a`` and ``b``; returns the root of the joined set."""
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.p[max(ra, rb)] = min(ra, rb)
        return min(ra, rb)
