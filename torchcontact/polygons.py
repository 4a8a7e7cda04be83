"""Convex decomposition of simple polygons (MuJoCo collides convex hulls): ear clipping, then
Hertel-Mehlhorn merging of triangles across diagonals while the union stays convex."""
from __future__ import annotations

import numpy as np


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _is_convex(poly: np.ndarray) -> bool:
    n = len(poly)
    return all(_cross(poly[i], poly[(i + 1) % n], poly[(i + 2) % n]) >= -1e-12 for i in range(n))


def triangulate(v: np.ndarray) -> list[tuple[int, int, int]]:
    """Ear clipping of a counter-clockwise simple polygon ``(V, 2)``: index triples."""
    idx = list(range(len(v)))
    tris = []
    guard = 0
    while len(idx) > 3 and guard < 10 * len(v) ** 2:
        guard += 1
        n = len(idx)
        for k in range(n):
            i, j, l = idx[(k - 1) % n], idx[k], idx[(k + 1) % n]
            if _cross(v[i], v[j], v[l]) <= 1e-15:
                continue  # reflex or flat corner: not an ear
            tri = (v[i], v[j], v[l])
            inside = False
            for m in idx:
                if m in (i, j, l):
                    continue
                p = v[m]
                if (_cross(tri[0], tri[1], p) >= 0 and _cross(tri[1], tri[2], p) >= 0
                        and _cross(tri[2], tri[0], p) >= 0):
                    inside = True
                    break
            if not inside:
                tris.append((i, j, l))
                idx.pop(k)
                break
        else:
            raise ValueError("polygon could not be triangulated: is it simple and counter-clockwise?")
    tris.append(tuple(idx))
    return tris


def convex_pieces(v: np.ndarray) -> list[np.ndarray]:
    """Counter-clockwise convex polygons whose union is the simple polygon ``v``."""
    v = np.asarray(v, dtype=np.float64)
    if _is_convex(v):
        return [v]
    pieces = [list(t) for t in triangulate(v)]
    merged = True
    while merged:
        merged = False
        for a in range(len(pieces)):
            for b in range(a + 1, len(pieces)):
                pa, pb = pieces[a], pieces[b]
                shared = [(x, y) for x, y in zip(pa, pa[1:] + pa[:1]) if (y, x) in zip(pb, pb[1:] + pb[:1])]
                if not shared:
                    continue
                x, y = shared[0]
                # splice pb into pa across the shared edge x -> y (pb has y -> x)
                ia, ib = pa.index(y), pb.index(x)
                rest = pb[ib + 1:] + pb[:ib]
                rest = rest[rest.index(y) + 1:] + rest[:rest.index(y)] if y in rest else rest
                cand = pa[:ia] + rest + pa[ia:]
                if len(set(cand)) == len(cand) and _is_convex(v[cand]):
                    pieces[a] = cand
                    pieces.pop(b)
                    merged = True
                    break
            if merged:
                break
    return [v[p] for p in pieces]
