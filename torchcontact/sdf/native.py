"""Neural and grid SDFs as one generated C kernel per architecture, for the fastest CPU queries.

:class:`NativeSDF` writes C for the value and input gradient of a :class:`NeuralSDF` (grid
encoding, tri-planes or Fourier features, any MLP) or a :class:`GridSDF`, compiles it once with
the system C compiler (cached under ``$TORCHCONTACT_CACHE`` or ``~/.cache/torchcontact``) and calls
it through ``ctypes``. The kernel evaluates 16 points at a time with every loop over those points
innermost, so the compiler vectorises the whole network, and keeps a point's activations in
registers and L1 instead of writing each layer out as ``torch.compile``'s matmuls do (BENCHMARKS.md,
"SDF queries", has the speed). Sizes are compile-time constants and the weights
are read at run time, so one build serves every checkpoint of an architecture.
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import itertools
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import weakref
from pathlib import Path

import torch
from torch import nn

from .._checks import check_points
from .base import SDF
from .mesh import GridSDF
from .neural import PLANE_AXES, NeuralSDF

BLOCK = 16  # points per vector block: two AVX registers of float32; 8 and 32 measured slower
# below this many points one thread: starting a second costs about what it saves
PARALLEL_MIN = 4096
FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared", "-fopenmp")
_REAL = {torch.float32: "float", torch.float64: "double"}
_LIBS: dict[str, ctypes.CDLL] = {}
_LOCK = threading.Lock()

# exp without libm, so that loops calling it vectorise without -ffast-math (which would also let
# the compiler assume no NaN, and a NaN input must stay NaN): 2^n * p(r), |r| <= ln2 / 2, with a
# degree-6 (float) or degree-11 (double) Taylor polynomial by Horner's rule, relative error about 1e-7 / 1e-15.
# The argument is clamped to +-80: past it sigmoid and softplus are within 1e-34 of 0 (or of z) anyway.
_PRELUDE = r"""
#include <tgmath.h>
#include <stdint.h>
#include <string.h>
typedef REAL real;
/* 32-byte vectors (AVX; two NEON registers elsewhere): the register-blocked matrix products */
typedef real vec __attribute__((vector_size(32)));
static inline vec vld(const real* p) { vec v; memcpy(&v, p, sizeof v); return v; }
static inline void vst(real* p, vec v) { memcpy(p, &v, sizeof v); }
static inline real vexp(real x) {
  x = x < (real)-80 ? (real)-80 : (x > (real)80 ? (real)80 : x);
  real n = floor(x * (real)1.4426950408889634 + (real)0.5);
  real r = x - n * (real)0.6931471805599453;
  real p;
  TAYLOR
#if IS_DOUBLE
  int64_t bits = ((int64_t)n + 1023) << 52; double s; memcpy(&s, &bits, 8);
#else
  int32_t bits = ((int32_t)n + 127) << 23; float s; memcpy(&s, &bits, 4);
#endif
  return p * s;
}
/* comparisons, not fmin / fmax: a NaN coordinate stays NaN */
static inline real clamp1(real x) { return x < (real)-1 ? (real)-1 : (x > (real)1 ? (real)1 : x); }
/* an index-safe cell: NaN fails both tests and lands in cell 0; the NaN itself reaches the output
   through x. (Comparisons, not fmin / fmax: without -ffinite-math-only those are calls, and the
   loop does not vectorise.) */
static inline int32_t cell(real u, int last) { real i = floor(u); return (int32_t)(i >= (real)0 ? (i < (real)last ? i : (real)last) : (real)0); }
"""

_DRIVER = r"""
/* point p's coordinate a at cols[a][p * sx]; its value at outs[0][p], gradient a at outs[1 + a][p * sy].
   OpenMP: the kernel's threads are torch's own (the same libgomp.so.1, loaded once), so it does not
   compete for the cores with torch's pool, which spins for a while after each parallel op. */
void query(int64_t n, const real* const* cols, int64_t sx, real* const* outs, int64_t sy, const real* P, int threads) {
  int64_t nblk = (n + B - 1) / B;
  #pragma omp parallel for num_threads(threads) schedule(static) if(threads > 1)
  for (int64_t k = 0; k < nblk; ++k) {
    int64_t p = k * B;
    block(p, (int)(n - p < B ? n - p : B), cols, sx, outs, sy, P);
  }
}
"""


def _horner(degree: int) -> str:
    """``p = sum_k r^k / k!`` by Horner's rule, as C (the coefficients as literals: no divisions)."""
    c = [1.0]
    for k in range(1, degree + 1):
        c.append(c[-1] / k)
    return f"p = (real){c[-1]!r};" + "".join(f" p = p * r + (real){v!r};" for v in reversed(c[:-1]))


def _hoist(dim: int) -> str:
    """The column and output pointers as locals: read through ``cols[a]`` inside a loop, the
    vectoriser cannot prove them loop-invariant and gives up."""
    return ("".join(f"  const real* restrict X{a} = cols_[{a}];\n" for a in range(dim))
            + "".join(f"  real* restrict Y{k} = outs_[{k}];\n" for k in range(dim + 1)))


def _matvec(dst: str, src: str, n_out: int, n_in: int, weight, bias, vl: int, scale: str | None = None) -> str:
    """C for ``dst[j][b] = bias(j) + sum_i weight(j, i) src[i][b]`` (times ``scale[j][b]`` if given) over a
    block of points, register-blocked: a group of outputs accumulates in vector registers while ``i``
    runs, so the FMAs form independent chains instead of one chain through memory (3x faster here).
    ``weight(j, i)``, ``bias(j)``: C expressions; ``vl``: lanes per vector."""
    nv = BLOCK // vl
    group = max(1, 8 // nv)  # 8 accumulators: enough chains to hide the FMA latency, registers to spare
    out = []
    for j0 in range(0, n_out, group):
        js = range(j0, min(j0 + group, n_out))
        acc = [[f"A{k}_{v}" for v in range(nv)] for k in range(len(js))]
        init = [(f"(vec){{0}} + {bias(j)}" if bias else "(vec){0}") for j in js]
        out.append("  { vec " + ", ".join(f"{acc[k][v]} = {init[k]}" for k in range(len(js)) for v in range(nv)) + ";")
        out.append(f"    for (int i = 0; i < {n_in}; ++i) {{")
        out.append("      " + " ".join(f"vec x{v} = vld(&{src}[i][{v * vl}]);" for v in range(nv)))
        for k, j in enumerate(js):
            out.append(f"      {{ const real w = {weight(j, 'i')}; "
                       + " ".join(f"{acc[k][v]} += w * x{v};" for v in range(nv)) + " }")
        out.append("    }")
        for k, j in enumerate(js):
            for v in range(nv):
                val = acc[k][v] if scale is None else f"{acc[k][v]} * vld(&{scale}[{j}][{v * vl}])"
                out.append(f"    vst(&{dst}[{j}][{v * vl}], {val});")
        out.append("  }")
    return "\n".join(out)


def _simd(body: str) -> str:
    return f"  #pragma omp simd\n  for (int b = 0; b < B; ++b) {{ {body} }}\n"


class _Packer:
    """Parameters in one flat array, each at an offset the generated C reads as a constant."""

    def __init__(self):
        self.parts, self.size = [], 0

    def add(self, t: torch.Tensor) -> int:
        t = t.detach().reshape(-1).to(torch.float64)
        off = self.size
        self.parts.append(t)
        self.size += t.numel()
        return off

    def tensor(self, dtype) -> torch.Tensor:
        return torch.cat(self.parts).to(dtype).contiguous()


def _neural_kernel(m: NeuralSDF, vl: int) -> tuple[str, _Packer]:
    """C for one 16-point block of ``m``'s value and input gradient (the closed form of
    :meth:`NeuralSDF.value_and_gradient_columns`), and the packed parameters it reads. ``vl``: lanes
    per 32-byte vector (8 float, 4 double)."""
    D = m.dim
    pk = _Packer()
    o_c = pk.add(m.centre)
    # the box's half-sides as torch computes them, in the model's dtype, and a division as in
    # forward(): on the box's faces the gradient jumps, and a different rounding would pick the other side
    o_den = pk.add(m.scale * m.axis_scale)
    o_ax = pk.add(m.axis_scale)
    o_s = pk.add(m.scale)
    lines = [f"  real x[{D}][B], h[W0][B], jac[{D}][W0][B];"]
    for a in range(D):
        lines.append(_simd(f"int q = b < nb ? b : nb - 1; x[{a}][b] = (X{a}[(p0 + q) * SX] - P[{o_c + a}]) / P[{o_den + a}];"
                           f" h[{a}][b] = clamp1(x[{a}][b]);"))
    k = D  # the next encoding row
    if m.encoding == "fourier":
        Bm = m.B.double()
        o_B = pk.add(Bm)
        nf = Bm.shape[0]
        lines.append(f"  for (int f = 0; f < {nf}; ++f) {{\n" + _simd(
            "real z = (real)6.283185307179586 * (" + " + ".join(f"P[{o_B} + f * {D} + {a}] * h[{a}][b]" for a in range(D))
            + f"); real sn = sin(z), cs = cos(z); h[{k} + f][b] = sn; h[{k + nf} + f][b] = cs; "
            + " ".join(f"jac[{a}][{k} + f][b] = (real)6.283185307179586 * P[{o_B} + f * {D} + {a}] * cs; "
                       f"jac[{a}][{k + nf} + f][b] = -(real)6.283185307179586 * P[{o_B} + f * {D} + {a}] * sn;"
                       for a in range(D))) + "  }")
        k += 2 * nf
        active = [[a] for a in range(D)] + [list(range(D)) for _ in range(2 * nf)]  # the axes each row's Jacobian has
    else:
        F = m.arch["features"]
        levels = [(G, tuple(range(D))) for G in m.grids]
        if hasattr(m, "planes"):
            levels += [(Pl, PLANE_AXES[i % 3]) for i, Pl in enumerate(m.planes)]
        active = [[a] for a in range(D)]  # the axes each row's Jacobian has
        for G, axes in levels:
            r = G.shape[-1] - 1
            # features last: a corner's features are adjacent, the cell's corners one row apart
            o_t = pk.add(G[0].reshape(F, -1).T)
            strides = [1, r + 1, (r + 1) ** 2][:len(axes)]
            body = [f"real u{i} = (h[{a}][b] + 1) * (real){0.5 * r!r}; int32_t i{i} = cell(u{i}, {r - 1});"
                    f" real f{i} = u{i} - (real)i{i};" for i, a in enumerate(axes)]
            body.append("int32_t o = " + " + ".join(f"i{i} * {s * F}" for i, s in enumerate(strides)) + f" + {o_t};")
            for f in range(F):
                if len(axes) == 2:
                    sy = strides[1] * F
                    body.append(
                        f"{{ real v00 = P[o + {f}], v10 = P[o + {F + f}], v01 = P[o + {sy + f}], v11 = P[o + {sy + F + f}];"
                        f" real c1 = v10 - v00, c2 = v01 - v00, c3 = v11 - v10 - v01 + v00;"
                        f" h[{k}][b] = v00 + f0 * (c1 + c3 * f1) + c2 * f1;"
                        f" jac[{axes[0]}][{k}][b] = (c1 + c3 * f1) * (real){0.5 * r!r};"
                        f" jac[{axes[1]}][{k}][b] = (c2 + c3 * f0) * (real){0.5 * r!r}; }}")
                else:
                    sy, sz = strides[1] * F, strides[2] * F
                    v = {(i, j, l): f"P[o + {i * F + j * sy + l * sz + f}]" for i in (0, 1) for j in (0, 1) for l in (0, 1)}
                    body.append(
                        "{ " + " ".join(f"real v{i}{j}{l} = {e};" for (i, j, l), e in v.items())
                        + " real c0 = v000, c1 = v100 - c0, c2 = v010 - c0, c3 = v001 - c0;"
                        " real c4 = v110 - v100 - v010 + c0, c5 = v101 - v100 - v001 + c0, c6 = v011 - v010 - v001 + c0;"
                        " real c7 = v111 - v110 - v101 - v011 + v100 + v010 + v001 - c0;"
                        " real px = c1 + c4 * f1 + c5 * f2 + c7 * f1 * f2;"
                        f" h[{k}][b] = c0 + c2 * f1 + c3 * f2 + c6 * f1 * f2 + f0 * px;"
                        f" jac[0][{k}][b] = px * (real){0.5 * r!r};"
                        f" jac[1][{k}][b] = (c2 + c4 * f0 + c6 * f2 + c7 * f0 * f2) * (real){0.5 * r!r};"
                        f" jac[2][{k}][b] = (c3 + c5 * f0 + c6 * f1 + c7 * f0 * f1) * (real){0.5 * r!r}; }}")
                active.append(list(axes))
                k += 1
            lines.append(_simd(" ".join(body)))
    W0 = k
    lins = [mod for mod in m.net if isinstance(mod, nn.Linear)]
    silu = m.arch.get("activation", "softplus") == "silu"
    # forward: z_q = W_q a_{q-1} + b_q, a_q = act(z_q); keep act'(z_q) for the backward pass
    width, src, o_ws = W0, "h", []
    for q, lin in enumerate(lins[:-1]):
        H = lin.out_features
        o_w, o_b = pk.add(lin.weight), pk.add(lin.bias)
        o_ws.append(o_w)
        lines.append(f"  real z{q}[{H}][B], a{q}[{H}][B], d{q}[{H}][B];")
        lines.append(_matvec(f"z{q}", src, H, width, lambda j, i, o=o_w, w=width: f"P[{o + j * w} + {i}]",
                             lambda j, o=o_b: f"P[{o + j}]", vl))
        if silu:  # d/dz z sigmoid(z) = s (1 + z (1 - s))
            act = f"real z = z{q}[j][b]; real s = 1 / (1 + vexp(-z)); a{q}[j][b] = z * s; d{q}[j][b] = s * (1 + z * (1 - s));"
        else:  # Softplus(beta) with torch's threshold of 20: slope 1 above it
            beta = float(m.net[1].beta)
            act = (f"real z = z{q}[j][b]; real t = z * (real){beta!r}; int big = t > 20; real e = vexp(big ? 0 : t);"
                   f" a{q}[j][b] = big ? z : log1p(e) / (real){beta!r}; d{q}[j][b] = big ? 1 : e / (1 + e);")
        lines.append(f"  for (int j = 0; j < {H}; ++j) {{\n" + _simd(act) + "  }")
        width, src = H, f"a{q}"
    o_w, o_b = pk.add(lins[-1].weight), pk.add(lins[-1].bias)
    nh = len(lins) - 1
    top = f"d{nh - 1}[j][b]" if nh else "1"
    lines.append("  real out[B];\n" + _simd(f"out[b] = P[{o_b}];")
                 + (f"  real g{nh}[{width}][B];\n" if nh else "")
                 + f"  for (int j = 0; j < {width}; ++j) {{ const real w = P[{o_w} + j];\n"
                 + _simd(f"out[b] += w * {src}[j][b];" + (f" g{nh}[j][b] = w * {top};" if nh else "")) + "  }")
    # backward, fused with each activation's slope: g_q = (W_q^T g_{q+1}) * act'(z_{q-1})
    for q in reversed(range(1, nh)):
        H, I = lins[q].out_features, lins[q].in_features
        lines.append(f"  real g{q}[{I}][B];")
        lines.append(_matvec(f"g{q}", f"g{q + 1}", I, H, lambda i, j, o=o_ws[q], w=I: f"P[{o + i} + {w} * {j}]",
                             None, vl, scale=f"d{q - 1}"))
    # the first layer's rows straight into d out / d xc_a = g_a + sum_k g_k d h_k / d xc_a (each row
    # unrolled, with only the axes its Jacobian has)
    lines.append(f"  real {', '.join(f'gx{a}[B]' for a in range(D))};\n"
                 + _simd(" ".join(f"gx{a}[b] = 0;" for a in range(D))))
    if nh:
        lines.append("  real gh[W0][B];")
        lines.append(_matvec("gh", "g1", W0, lins[0].out_features,
                             lambda i, j, o=o_ws[0]: f"P[{o + i} + {W0} * {j}]", None, vl))
    for i in range(W0):
        row = f"gh[{i}][b]" if nh else f"P[{o_w + i}]"
        lines.append(_simd(" ".join((f"gx{a}[b] += {row};" if i < D else f"gx{a}[b] += {row} * jac[{a}][{i}][b];")
                                    for a in active[i])))
    tail = ["real e[%d], s2 = 0, bad = 0;" % D]
    for a in range(D):
        tail.append(f"e[{a}] = (x[{a}][b] - h[{a}][b]) * P[{o_ax + a}]; s2 += e[{a}] * e[{a}]; bad += x[{a}][b] - x[{a}][b];")
    tail.append("real rn = sqrt(s2 + (real)1e-30);")
    tail.append(f"Y0[p0 + b] = (out[b] + rn) * P[{o_s}] + bad;")
    for a in range(D):
        tail.append(f"Y{a + 1}[(p0 + b) * SY] = ((fabs(x[{a}][b]) <= 1 ? gx{a}[b] : 0) + e[{a}] * P[{o_ax + a}] / rn)"
                    f" / P[{o_ax + a}] + bad;")
    lines.append("  for (int b = 0; b < nb; ++b) { " + " ".join(tail) + " }")
    body = "\n".join(lines)
    head = (f"#define B {BLOCK}\n#define W0 {W0}\n"
            "static inline void block(int64_t p0, int nb, const real* const* cols_, int64_t SX, real* const* outs_, int64_t SY,"
            " const real* P) {\n"
            + _hoist(D))
    return head + body + "\n}\n", pk


def _grid_kernel(g: GridSDF, vl: int) -> tuple[str, _Packer]:
    """C for one 16-point block of ``g``'s interpolant and its exact gradient (as ``GridSDF._eval``),
    and the packed parameters; ``vl`` unused (no matrix products)."""
    D = g.dim
    pk = _Packer()
    o_coef = pk.add(g.coef)  # cell-major: a point reads its cell's 2^D coefficients in one row
    o_lo, o_hi, o_inv = pk.add(g.lo), pk.add(g.hi), pk.add(1.0 / g.cell)
    nc = 2 ** D
    strides = [1] * D
    for a in range(D - 2, -1, -1):
        strides[a] = strides[a + 1] * g.res[a + 1]
    body = [f"int q = b < nb ? b : nb - 1; real s2 = 0, bad = 0; int32_t o = {o_coef};"]
    for a in range(D):
        body.append(f"real x{a} = X{a}[(p0 + q) * SX]; bad += x{a} - x{a};"
                    f" real q{a} = x{a} < lo{a} ? lo{a} : (x{a} > hi{a} ? hi{a} : x{a});"
                    f" real e{a} = x{a} - q{a}; s2 += e{a} * e{a};"
                    f" real u{a} = (q{a} - P[{o_lo + a}]) * P[{o_inv + a}]; int32_t i{a} = cell(u{a}, {g.res[a] - 1});"
                    f" real f{a} = u{a} - (real)i{a}; o += i{a} * {strides[a] * nc};")
    body.append("real outside = s2 > 0 ? sqrt(s2) : 0; real inv = 1 / (outside > (real)1e-12 ? outside : (real)1e-12);")
    body.append(" ".join(f"real c{k} = P[o + {k}];" for k in range(nc)))
    if D == 2:
        body.append("real pr0 = c1 + c3 * f1, pr1 = c2 + c3 * f0; real v = c0 + c2 * f1 + f0 * pr0 + outside;")
    else:
        body.append("real pr0 = c1 + c4 * f1 + c5 * f2 + c7 * f1 * f2;"
                    " real v = c0 + c2 * f1 + c3 * f2 + c6 * f1 * f2 + f0 * pr0 + outside;"
                    " real pr1 = c2 + c4 * f0 + c6 * f2 + c7 * f0 * f2, pr2 = c3 + c5 * f0 + c6 * f1 + c7 * f0 * f1;")
    body.append("r0[b] = v + bad;")
    for a in range(D):
        body.append(f"r{a + 1}[b] = (e{a} != 0 ? e{a} * inv : pr{a} * P[{o_inv + a}]) + bad;")
    res = ", ".join(f"r{k}[B]" for k in range(D + 1))
    store = "Y0[p0 + b] = r0[b]; " + " ".join(f"Y{k}[(p0 + b) * SY] = r{k}[b];" for k in range(1, D + 1))
    src = (f"#define B {BLOCK}\nstatic inline void block(int64_t p0, int nb, const real* const* cols_, int64_t SX,"
           " real* const* outs_, int64_t SY,"
           f" const real* P) {{\n" + _hoist(D) + f"  real {res};\n"
           # the bounds as locals: a load under ?: may fault, so the vectoriser will not if-convert it
           + "".join(f"  const real lo{a} = P[{o_lo + a}], hi{a} = P[{o_hi + a}];\n" for a in range(D))
           + _simd(" ".join(body))
           + f"  for (int b = 0; b < nb; ++b) {{ {store} }}\n}}\n")
    return src, pk


def _cache_dir() -> Path:
    root = os.environ.get("TORCHCONTACT_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "torchcontact")
    return Path(root) / "native"


@functools.cache
def _machine_key() -> str:
    """-march=native code runs only on the CPU it was built for: the key names it."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu += "".join(line for line in fh if line.startswith(("model name", "flags")))[:4000]
    except OSError:
        pass
    return cpu


def _fallback_dir() -> Path:
    """Where builds go when the cache folder cannot be written (a read-only home)."""
    return Path(tempfile.gettempdir()) / f"torchcontact-{os.getuid() if hasattr(os, 'getuid') else 'user'}" / "native"


def _writable_cache() -> Path:
    for d in (_cache_dir(), _fallback_dir()):
        try:
            d.mkdir(parents=True, exist_ok=True)
            if os.access(d, os.W_OK):
                return d
        except OSError:
            pass
    raise OSError(f"NativeSDF: neither {_cache_dir()} nor {_fallback_dir()} can be written (set TORCHCONTACT_CACHE)")


def _compile(cc: str, source: str, out: Path) -> None:
    """``source`` compiled to ``out`` through a temporary file beside it, then renamed (atomic: a
    concurrent build of the same key writes the same file)."""
    fd, tmp_c = tempfile.mkstemp(dir=out.parent, suffix=".c")
    with os.fdopen(fd, "w") as fh:
        fh.write(source)
    tmp_so = tmp_c[:-2] + ".so.tmp"
    try:
        for flags in (FLAGS, tuple(f for f in FLAGS if f != "-march=native"),
                      tuple(f for f in FLAGS if f not in ("-march=native", "-fopenmp"))):
            res = subprocess.run([cc, *flags, tmp_c, "-o", tmp_so, "-lm"], capture_output=True, text=True)
            if res.returncode == 0:
                break
        else:
            raise RuntimeError(f"NativeSDF: {cc} failed (exit {res.returncode}):\n{res.stderr[-4000:]}")
        os.replace(tmp_so, out)
    finally:
        for t in (tmp_c, tmp_so):
            if os.path.exists(t):
                os.remove(t)


def build(source: str) -> ctypes.CDLL:
    """Compile ``source`` to a shared library (cached by its hash, the compiler, flags and CPU) and load it.

    ``FLAGS`` first; a compiler that refuses ``-march=native`` or ``-fopenmp`` (Apple's clang refuses the
    latter) gets the flags without them: slower code (one thread, no AVX), the same function."""
    cc = os.environ.get("CC", "cc")
    key = hashlib.sha256("\n".join((source, cc, " ".join(FLAGS), _machine_key())).encode()).hexdigest()[:24]
    with _LOCK:
        if key in _LIBS:
            return _LIBS[key]
        name = f"sdf_{key}.so"
        out = next((d / name for d in (_cache_dir(), _fallback_dir()) if (d / name).is_file()), None)
        if out is None:
            if shutil.which(cc) is None:
                raise RuntimeError(f"NativeSDF needs a C compiler: CC={cc!r} was not found on PATH "
                                   f"(install gcc or clang, or set CC; CompiledSDF needs one too)")
            out = _writable_cache() / name
            _compile(cc, source, out)
        lib = ctypes.CDLL(str(out))
        lib.query.restype = None
        lib.query.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64,
                              ctypes.c_void_p, ctypes.c_int]
        _LIBS[key] = lib
        return lib


# torch.compile cannot trace a ctypes call: inside compiled code the kernel runs as this custom op,
# which finds its NativeSDF by handle (and outside it, directly: the dispatcher costs microseconds)
_INSTANCES: "weakref.WeakValueDictionary[int, NativeSDF]" = weakref.WeakValueDictionary()
_HANDLES = itertools.count()


@torch.library.custom_op("torchcontact::native_sdf_columns", mutates_args=())
def _columns_op(handle: int, cols: list[torch.Tensor]) -> list[torch.Tensor]:
    return list(_INSTANCES[handle]._columns(tuple(cols)))


@_columns_op.register_fake
def _(handle, cols):
    shape = torch.broadcast_shapes(*(c.shape for c in cols))
    return [cols[0].new_empty(shape) for _ in range(len(cols) + 1)]


class NativeSDF(SDF):
    """``sdf`` (a :class:`NeuralSDF` or :class:`GridSDF`) with its value-and-gradient query as generated C.

    CPU only, float32 or float64 points (each its own build, on first use: about a second with gcc),
    computed as the wrapped SDF computes them: a NeuralSDF in its weights' dtype, a GridSDF in the points'.
    Points that require grad (a caller differentiating through the gradient) and CUDA tensors take
    the wrapped SDF's own path. ``threads``: worker threads per query (default ``torch.get_num_threads()``;
    queries under 4,096 points run on the calling thread). The weights are copied at construction:
    build a new ``NativeSDF`` after changing them.
    ``points: (..., dim) m -> (distance (...) m, gradient (..., dim))``.
    """

    def __init__(self, sdf: SDF, threads: int | None = None):
        if isinstance(sdf, NeuralSDF):
            self._kernel = _neural_kernel
        elif isinstance(sdf, GridSDF):
            self._kernel = _grid_kernel
        else:
            raise TypeError(f"NativeSDF takes a NeuralSDF or a GridSDF, got {type(sdf).__name__} "
                            f"(CompiledSDF takes any SDF)")
        if threads is not None and int(threads) < 1:
            raise ValueError(f"threads must be a positive number, got {threads!r}")
        self.sdf = sdf
        self.dim = sdf.dim
        self.convex = sdf.convex
        self.threads = None if threads is None else int(threads)
        packer = self._kernel(sdf, 8)[1]  # the same parameters for either dtype's kernel
        if packer.size >= 2 ** 31:
            raise ValueError(f"NativeSDF: {packer.size} parameters, more than its 32-bit offsets reach")
        self._params = {dt: packer.tensor(dt) for dt in _REAL}
        self._libs: dict = {}
        self._model_dtype = sdf.centre.dtype if isinstance(sdf, NeuralSDF) and sdf.centre.dtype in _REAL else None
        self._handle = next(_HANDLES)
        _INSTANCES[self._handle] = self
        self._lib(torch.float32)  # build now: a missing compiler shows here, not in a planning loop

    def _lib(self, dtype):
        if dtype not in self._libs:
            real = _REAL[dtype]
            defs = f"#define REAL {real}\n#define IS_DOUBLE {int(real == 'double')}\n#define TAYLOR {_horner(11 if real == 'double' else 6)}\n"
            source = self._kernel(self.sdf, 32 // torch.empty((), dtype=dtype).element_size())[0]
            self._libs[dtype] = build(defs + _PRELUDE + source + _DRIVER)
        return self._libs[dtype]

    def _native_ok(self, points) -> bool:
        if points.device.type != "cpu" or points.dtype not in _REAL or (points.requires_grad and torch.is_grad_enabled()):
            return False
        # under torch.func (vmap, grad) the tensors are wrappers without a buffer of their own
        return torch.compiler.is_compiling() or not torch._C._functorch.is_functorch_wrapped_tensor(points)

    def _query(self, n, cols, sx, value, grads, sy, dtype):
        """The kernel on raw buffers: coordinate ``a`` of point ``p`` at ``cols[a] + p * sx``."""
        threads = 1 if n < PARALLEL_MIN else (self.threads or torch.get_num_threads())
        self._lib(dtype).query(n, (ctypes.c_void_p * self.dim)(*cols), sx,
                               (ctypes.c_void_p * (self.dim + 1))(value, *grads), sy,
                               self._params[dtype].data_ptr(), threads)

    def value_and_gradient_columns(self, cols):
        cols = tuple(cols)
        if not self._native_ok(cols[0]) or any(c.requires_grad and torch.is_grad_enabled() for c in cols):
            return self.sdf.value_and_gradient_columns(cols)
        if torch.compiler.is_compiling():
            return tuple(_columns_op(self._handle, [c.to(cols[0].dtype) for c in cols]))
        return self._columns(cols)

    def _compute_dtype(self, dtype):
        # a NeuralSDF computes in its weights' dtype whatever the points' (forward() casts them),
        # and so does its kernel: CRISP's float64 merits then agree with its autograd Jacobians
        return self._model_dtype or dtype

    def _columns(self, cols):
        ref = cols[0]
        dt = self._compute_dtype(ref.dtype)
        shape = ref.shape
        if any(c.shape != shape for c in cols):
            shape = torch.broadcast_shapes(*(c.shape for c in cols))
        # (the per-call Python cost, a few microseconds a tensor op, matters at 1e4 points: copy
        # only columns that need it)
        flat = [c if c.dtype == dt and c.shape == shape and c.is_contiguous()
                else c.detach().to(dt).expand(shape).contiguous() for c in cols]
        outs = [torch.empty(shape, dtype=dt) for _ in range(self.dim + 1)]
        self._query(outs[0].numel(), [c.data_ptr() for c in flat], 1,
                    outs[0].data_ptr(), [o.data_ptr() for o in outs[1:]], 1, dt)
        return tuple(o.to(ref.dtype) for o in outs)

    def distance_and_gradient(self, points):
        check_points("points", points, self.dim)
        if not self._native_ok(points):
            return self.sdf.distance_and_gradient(points)
        if torch.compiler.is_compiling():
            value, *grads = self.value_and_gradient_columns(points.unbind(-1))
            return value, torch.stack(grads, dim=-1)
        # points read and the gradient written in place, (n, dim) row-major: no column copies
        dt = self._compute_dtype(points.dtype)
        pts = points.detach().reshape(-1, self.dim).to(dt).contiguous()
        n = pts.shape[0]
        value = torch.empty(n, dtype=dt)
        grad = torch.empty(n, self.dim, dtype=dt)
        size = pts.element_size()
        p0, g0 = pts.data_ptr(), grad.data_ptr()
        self._query(n, [p0 + a * size for a in range(self.dim)], self.dim, value.data_ptr(),
                    [g0 + a * size for a in range(self.dim)], self.dim, dt)
        return value.reshape(points.shape[:-1]).to(points.dtype), grad.reshape(points.shape).to(points.dtype)

    def distance_and_gradient_xy(self, x, y):
        if self.dim != 2:
            raise ValueError(f"distance_and_gradient_xy needs a 2D SDF, this one is {self.dim}D")
        return self.value_and_gradient_columns((x, y))

    def _distance(self, points):
        if not self._native_ok(points):
            return self.sdf._distance(points)
        return self.distance_and_gradient(points)[0]

    def bounds(self):
        return self.sdf.bounds()

    def boundary_points(self, n):
        return self.sdf.boundary_points(n)
