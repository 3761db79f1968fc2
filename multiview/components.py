"""Union-find over (view, local id) regions: the components that become T_R's columns (thesis 4.3.2)."""

from __future__ import annotations


class RegionComponents:
    """Union-find over (view, local) regions that refuses to join two objects seen apart in one view."""

    def __init__(self, nodes: list[tuple[int, int]], neighbours: list[set[tuple[int, int]]]) -> None:
        self.parent = {n: n for n in nodes}
        self.members = {n: [n] for n in nodes}
        self.neighbours = neighbours

    def find(self, n: tuple[int, int]) -> tuple[int, int]:
        """The root (smallest member once joined) of the component holding region ``n``."""
        while self.parent[n] != n:
            self.parent[n] = self.parent[self.parent[n]]
            n = self.parent[n]
        return n

    def compatible(self, ra: tuple[int, int], rb: tuple[int, int]) -> bool:
        """Two components may join when, in every view showing both, they touch (a split region)."""
        va: dict[int, list[int]] = {}
        for v, loc in self.members[ra]:
            va.setdefault(v, []).append(loc)
        for v, loc in self.members[rb]:
            if v in va and not any(tuple(sorted((loc, o))) in self.neighbours[v] for o in va[v]):
                return False
        return True

    def union(self, a: tuple[int, int], b: tuple[int, int]) -> bool:
        """Join the components of ``a`` and ``b`` when ``compatible``; False when refused."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        if not self.compatible(ra, rb):
            return False
        if rb < ra:
            ra, rb = rb, ra
        self.parent[rb] = ra
        self.members[ra] += self.members.pop(rb)
        return True
