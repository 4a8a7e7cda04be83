"""Any SDF with its value-and-gradient query compiled by ``torch.compile``.

The query runs on coordinate columns (fields first), so inductor reads and writes contiguous
vectors; points ``(..., dim)`` are split into columns and joined again outside the compiled graph.
Large queries run in blocks that stay in cache.
"""
from __future__ import annotations

import types

import torch

from .._checks import check_points
from .base import SDF

# Blocks of 4,096 and of 65,536 points measured within the machine's noise of each other for the
# neural SDF (interleaved, 1e4 and 1e5 points); the larger block has fewer calls' overhead.
DEFAULT_BLOCK = 1 << 16


class CompiledSDF(SDF):
    """Wraps ``sdf``; the same function, its value-and-gradient query compiled (first call: seconds).

    ``block``: points per compiled call.
    ``sdf.value_and_gradient_columns`` is what gets compiled: a closed form for :class:`GridSDF`
    and :class:`NeuralSDF`, the stacked ``distance_and_gradient`` for every other SDF. Points that
    require grad (a caller differentiating through the gradient) take the wrapped SDF's eager path.
    ``points: (..., dim) m -> (distance (...) m, gradient (..., dim))``.
    """

    def __init__(self, sdf: SDF, block: int = DEFAULT_BLOCK, **compile_kwargs):
        if not isinstance(sdf, SDF):
            raise TypeError(f"CompiledSDF wraps an SDF, got {type(sdf).__name__}")
        if int(block) < 1:
            raise ValueError(f"block must be a positive number of points, got {block!r}")
        self.sdf = sdf
        self.dim = sdf.dim
        self.convex = sdf.convex
        self.block = int(block)
        # torch.compile's default shapes: the first size specialised, a second size (the ragged last
        # block, say) compiles once more with dynamic shapes, which then serve every size
        self._columns = torch.compile(_own_code(sdf.value_and_gradient_columns), **compile_kwargs)
        self._value = torch.compile(_own_code(sdf._distance), **compile_kwargs)

    def _distance(self, points):
        if points.requires_grad and torch.is_grad_enabled():
            return self.sdf._distance(points)
        return self._value(points)

    def distance_and_gradient(self, points):
        check_points("points", points, self.dim)
        if points.requires_grad and torch.is_grad_enabled():
            return self.sdf.distance_and_gradient(points)
        flat = points.reshape(-1, self.dim)
        d, g = [], []
        for i in range(0, max(len(flat), 1), self.block):
            cols = flat[i:i + self.block].T.contiguous()
            value, *grads = self._columns(tuple(cols))
            d.append(value)
            g.append(torch.stack(grads, dim=-1))
        d, g = (torch.cat(d), torch.cat(g)) if len(d) > 1 else (d[0], g[0])
        return d.reshape(points.shape[:-1]), g.reshape(points.shape)

    def distance_and_gradient_xy(self, x, y):
        if self.dim != 2:
            raise ValueError(f"distance_and_gradient_xy needs a 2D SDF, this one is {self.dim}D")
        if (x.requires_grad or y.requires_grad) and torch.is_grad_enabled():
            return self.sdf.distance_and_gradient_xy(x, y)
        return self._columns((x, y))

    def value_and_gradient_columns(self, cols):
        return self.sdf.value_and_gradient_columns(cols)

    def bounds(self):
        return self.sdf.bounds()

    def boundary_points(self, n):
        return self.sdf.boundary_points(n)


def _own_code(method):
    """``method`` rebound to a copy of its code object. Dynamo keeps compiled graphs, and its limit of
    8 recompiles, per code object: without the copy every CompiledSDF of one class shares them, and
    the ninth (network width, block size) in a process silently ran eager."""
    f = method.__func__
    g = types.FunctionType(f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__)
    g.__kwdefaults__ = f.__kwdefaults__
    return types.MethodType(g, method.__self__)
