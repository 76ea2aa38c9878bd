"""Smoothed 2D As-Rigid-As-Possible deformation (paper Eq. 2, after Levi & Gotsman 2015).

Why our own solver: the mesh lives in the cross-section plane, so every rotation is one angle. Written
as complex numbers (a vertex z = x + i z_W, a rotation u = e^{i theta}), the local step is closed form
(no SVD, no reflections) and the whole iteration is a handful of vectorised numpy operations plus two
triangular solves with a factor that is cached per constraint set. ``ropotter bench arap`` measures it
against Open3D's ``deform_as_rigid_as_possible`` (energy ``Smoothed``) and checks it against libigl.

Energy. Rotations live on vertex cells: the element ``e_k`` of Eq. 2 is the set of edges incident to
vertex k (its "spokes"), as in Sorkine & Alexa, Levi & Gotsman, Open3D and libigl's SPOKES energy, so
that lambda = 0 is exactly libigl's ``ARAP_ENERGY_TYPE_SPOKES``::

    E(x, u) = sum_k sum_{j in N(k)} c_kj |(x_k - x_j) - u_k (X_k - X_j)|^2
            + lambda * sum_k A_k sum_{l in N(k)} w_kl ||R_k - R_l||_F^2

with X the rest mesh M0, x the deformed mesh, c_kj = (cot a + cot b) / 2 the cotangent weights of the
rest mesh (clamped at 0; a Delaunay M0 built by ``mesh_init`` has none negative, so there they are
exactly libigl's), A_k the cell's barycentric area (a third of its triangles' area: the paper's
"triangle area" factor, which makes both terms scale like an area) and w_kl = c_kl the cotangent weight
of the edge joining the two cells (the paper's dual-mesh weight). In 2D ||R_k - R_l||_F^2 =
2 |u_k - u_l|^2.

Where Open3D's ``Smoothed`` differs: it weights neighbour rotations uniformly (1 / |N(k)|) times the
whole surface area instead of c_kl * A_k, updates all rotations at once from the previous iteration's
neighbours (Jacobi, which need not decrease the energy), averages an edge's cotangents over its
triangles (a boundary edge weighs twice ours), imposes constraints as identity rows, refactors its
SparseLU on every call and always starts from the rest shape.

Solver (local-global). Local: with the positions fixed, u_k minimises its terms exactly,
u_k = normalise(c_k + sum_l s_kl u_l) with c_k = sum_j c_kj (x_k - x_j) conj(X_k - X_j) and
s_kl = 2 lambda (A_k + A_l) w_kl; neighbouring cells are coupled, so the cells are greedily coloured and
updated one colour at a time (multi-colour Gauss-Seidel: every update is an exact block minimisation,
so the energy never increases). Global: with the rotations fixed, the positions solve L_ff x_f =
b_f - L_fc x_c, where L is the cotangent Laplacian (weights 2 c_kj), f the free and c the constrained
vertices; eliminating the constrained vertices leaves a symmetric positive definite system (the P1
stiffness matrix with Dirichlet rows removed). In reverse Cuthill-McKee order it is banded (about 40
wide for M0), so a LAPACK banded Cholesky factors it in a fraction of a millisecond, once per constraint
set, cached.
Iteration stops when the relative energy decrease falls under ``tol`` (never, with tol = 0) or at
``max_iter``.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_solve_banded, cholesky_banded
from scipy.sparse.csgraph import reverse_cuthill_mckee

try:  # SciPy's compiled CSR mat-vec without the dispatch overhead of `A @ x` (~10 us a call here)
    from scipy.sparse._sparsetools import csr_matvec as _csr_matvec
except ImportError:  # pragma: no cover - a SciPy without it falls back to the public operator
    _csr_matvec = None

_CACHE_SIZE = 8


class _Csr:
    """A complex CSR matrix with a lean product: the solver's inner loop is a few of these per iteration."""

    def __init__(self, A: sp.spmatrix) -> None:
        A = sp.csr_matrix(A, dtype=np.complex128)
        A.sort_indices()
        self.A = A
        self.shape = A.shape

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        if _csr_matvec is None:
            return self.A @ x
        y = np.zeros(self.shape[0], dtype=np.complex128)
        _csr_matvec(self.shape[0], self.shape[1], self.A.indptr, self.A.indices, self.A.data,
                    np.ascontiguousarray(x, dtype=np.complex128), y)
        return y


@dataclass(frozen=True)
class ArapSolution:
    """Result of one ARAP solve: deformed vertices (n,2) m, cell rotation angles (n,) rad, energy history.

    ``energies[0]`` is the energy of the initial guess with its best-fitting rotations, then one value
    after each local-global iteration (non-increasing).
    """

    vertices: np.ndarray
    angles: np.ndarray
    energies: np.ndarray
    iterations: int
    converged: bool

    @property
    def energy(self) -> float:
        return float(self.energies[-1])


def _as_points2d(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Signed areas (m^2) of 2D triangles, positive when counter-clockwise."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    ab, ac = b - a, c - a
    return 0.5 * (ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0])


def _signed_area2(z: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Twice the signed triangle areas for complex vertex positions (positive when CCW)."""
    ab = z[faces[:, 1]] - z[faces[:, 0]]
    ac = z[faces[:, 2]] - z[faces[:, 0]]
    return (np.conj(ab) * ac).imag


def greedy_colouring(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Colour the vertices of the graph with edges (i, j) so that no edge joins two equal colours."""
    nbrs: list[list[int]] = [[] for _ in range(n)]
    for a, b in zip(i.tolist(), j.tolist(), strict=True):
        nbrs[a].append(b)
        nbrs[b].append(a)
    colour = np.full(n, -1, dtype=np.int64)
    order = np.argsort([-len(x) for x in nbrs], kind="stable")  # high degree first: fewer colours
    for v in order.tolist():
        used = {int(colour[w]) for w in nbrs[v]}
        c = 0
        while c in used:
            c += 1
        colour[v] = c
    return colour


class SmoothedArap2D:
    """The rest mesh M0 with everything the solver precomputes once: weights, operators, colouring.

    ``rest_vertices`` (n,2) in metres, ``faces`` (m,3) vertex indices (any orientation; stored CCW),
    ``lam`` the smoothing weight lambda of Eq. 2 (dimensionless: the area factor carries the units).
    """

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray, lam: float = 0.1) -> None:
        X = _as_points2d("rest_vertices", rest_vertices)
        F = np.asarray(faces)
        if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
            raise ValueError(f"faces must have shape (M, 3) with M >= 1, got {F.shape}")
        if not np.issubdtype(F.dtype, np.integer):
            raise ValueError("faces must be integer vertex indices")
        F = F.astype(np.int64)
        n = X.shape[0]
        if F.min() < 0 or F.max() >= n:
            raise ValueError(f"faces reference vertices outside 0..{n - 1}")
        if not np.isfinite(lam) or lam < 0:
            raise ValueError(f"lam (smoothing weight) must be finite and >= 0, got {lam}")
        area = triangle_areas(X, F)
        scale2 = float(np.ptp(X, axis=0).max()) ** 2
        if np.any(np.abs(area) <= 1e-12 * max(scale2, 1e-30)):
            raise ValueError("faces contain degenerate (zero-area) triangles")
        F = np.where((area < 0)[:, None], F[:, [0, 2, 1]], F)
        area = np.abs(area)
        used = np.zeros(n, dtype=bool)
        used[F.ravel()] = True
        if not used.all():
            raise ValueError(f"{int((~used).sum())} rest vertices belong to no triangle")

        self.rest = X
        self.faces = F
        self.face_areas = area
        self.lam = float(lam)
        self.n = n
        z0 = X[:, 0] + 1j * X[:, 1]
        self._z0 = z0

        # cotangent of the angle at each corner, accumulated onto the opposite edge (half per triangle)
        ei, ej, cot = [], [], []
        for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            va, vb, vc = F[:, a], F[:, b], F[:, c]
            u1, u2 = X[vb] - X[va], X[vc] - X[va]
            dot = (u1 * u2).sum(1)
            cross = u1[:, 0] * u2[:, 1] - u1[:, 1] * u2[:, 0]
            ei.append(np.minimum(vb, vc))
            ej.append(np.maximum(vb, vc))
            cot.append(0.5 * dot / cross)
        ei, ej, cot = np.concatenate(ei), np.concatenate(ej), np.concatenate(cot)
        key = ei * n + ej
        uniq, inv = np.unique(key, return_inverse=True)
        self.edges = np.column_stack([uniq // n, uniq % n])
        raw = np.bincount(inv, weights=cot, minlength=len(uniq))
        # Negative cotangent weights (an obtuse angle opposite a boundary edge) make the energy
        # unbounded below; clamp them at 0 as Open3D does. M0 from ``mesh_init`` has none, so there the
        # energy is exactly libigl's.
        self.clamped_weights = int((raw < 0).sum())
        self.weights = np.maximum(raw, 0.0)
        i, j = self.edges[:, 0], self.edges[:, 1]
        self._i, self._j = i, j
        m = len(uniq)
        self._e0 = z0[i] - z0[j]
        self._we0c = self.weights * np.conj(self._e0)  # c_k contribution per edge: w conj(e0)
        self.boundary_edges = self.edges[np.bincount(inv, minlength=m) == 1]

        cell_area = np.zeros(n)
        np.add.at(cell_area, F.ravel(), np.repeat(area / 3.0, 3))
        self.cell_areas = cell_area

        rows = np.concatenate([i, j])
        cols = np.concatenate([np.arange(m), np.arange(m)])
        self._A_abs = _Csr(sp.csr_matrix((np.ones(2 * m), (rows, cols)), shape=(n, m)))
        w2 = 2.0 * self.weights
        off = sp.coo_matrix((np.concatenate([-w2, -w2]), (rows, np.concatenate([j, i]))), shape=(n, n))
        deg = np.bincount(rows, weights=np.concatenate([w2, w2]), minlength=n)
        self.laplacian = (off + sp.diags(deg)).tocsc()
        self.laplacian_csr = self.laplacian.tocsr()
        # reverse Cuthill-McKee once: the eliminated system stays banded, so a factorisation in natural
        # order is several times cheaper than SuperLU's own minimum-degree ordering
        self._rcm = reverse_cuthill_mckee(self.laplacian_csr, symmetric_mode=True).astype(np.int64)
        lc = self.laplacian.tocoo()
        low = lc.row >= lc.col
        self._L_lower = (lc.row[low].astype(np.int64), lc.col[low].astype(np.int64), lc.data[low])
        self._L_fast = _Csr(self.laplacian_csr)

        s = 2.0 * self.lam * (cell_area[i] + cell_area[j]) * np.maximum(self.weights, 0.0)
        self.smooth_pair_weights = s
        self._S = sp.coo_matrix((np.concatenate([s, s]), (rows, np.concatenate([j, i]))), shape=(n, n)).tocsr()
        # global right-hand side b_i = sum_j c_ij (u_i + u_j) e_ij = u_i (M 1)_i + (M u)_i, M_ij = c_ij e_ij
        we = self.weights * self._e0
        self._M = sp.coo_matrix((np.concatenate([we, -we]), (rows, np.concatenate([j, i]))), shape=(n, n)).tocsr()
        self._M1 = np.asarray(self._M.sum(axis=1)).ravel()
        self._M_fast = _Csr(self._M)
        self._K0 = 2.0 * float(self.weights @ (self._e0.real**2 + self._e0.imag**2))
        self._S2 = 2.0 * float(s.sum())
        colour = greedy_colouring(n, i, j)
        self.colours = colour
        self._colour_sets = [np.flatnonzero(colour == c) for c in range(int(colour.max()) + 1)]
        self._S_rows = [_Csr(self._S[idx]) for idx in self._colour_sets]
        self._S_fast = _Csr(self._S)
        self._cache: OrderedDict[bytes, tuple] = OrderedDict()
        self.factorisations = 0

    # ----------------------------------------------------------------- energy and local step
    def _c(self, z: np.ndarray) -> np.ndarray:
        dz = z[self._i] - z[self._j]
        return self._A_abs @ (dz * self._we0c)

    def _local(self, c: np.ndarray, u: np.ndarray | None, sweeps: int) -> np.ndarray:
        """Rotations minimising the energy for fixed positions (c from ``_c``), starting from ``u``."""
        mag = np.abs(c)
        best = np.where(mag > 0, c / np.where(mag > 0, mag, 1.0), 1.0 + 0j)
        if self.lam == 0.0:
            return best
        u = best if u is None else u.copy()
        for _ in range(sweeps):
            for idx, S_rows in zip(self._colour_sets, self._S_rows, strict=True):
                g = c[idx] + S_rows @ u
                a = np.abs(g)
                ok = a > 0
                u[idx[ok]] = g[ok] / a[ok]
        return u

    def _energy_fast(self, dz: np.ndarray, c: np.ndarray, u: np.ndarray, scale: np.ndarray | None = None,
                     K0: float | None = None) -> float:
        """Eq. 2 expanded: sum 2 c (|dz|^2 + |e0|^2) - 2 Re(u^H c) + 2 sum s - Re(u^H S u); with cell
        scales s_k the rest edges of cell k are s_k e0 (``K0`` then sum c |e0|^2 (s_i^2 + s_j^2))."""
        a = u if scale is None else scale * u
        e = (self._K0 if K0 is None else K0) + 2.0 * float(self.weights @ (dz.real**2 + dz.imag**2)) \
            - 2.0 * float(np.vdot(a, c).real)
        if self.lam > 0.0:
            e += self._S2 - float(np.vdot(u, self._S_fast @ u).real)
        return max(e, 0.0)

    def _energy(self, z: np.ndarray, u: np.ndarray) -> float:
        dz = z[self._i] - z[self._j]
        r1 = dz - u[self._i] * self._e0
        r2 = dz - u[self._j] * self._e0
        e = float(self.weights @ (r1.real**2 + r1.imag**2 + r2.real**2 + r2.imag**2))
        if self.lam > 0.0:
            du = u[self._i] - u[self._j]
            e += float(self.smooth_pair_weights @ (du.real**2 + du.imag**2))
        return e

    def best_angles(self, vertices: np.ndarray, sweeps: int = 200, tol: float = 1e-13) -> np.ndarray:
        """Cell rotation angles minimising the energy for the given deformed vertices."""
        z = self._complex(vertices)
        c = self._c(z)
        u = self._local(c, None, 0)
        if self.lam > 0.0:
            prev = self._energy(z, u)
            for _ in range(sweeps):
                u = self._local(c, u, 1)
                e = self._energy(z, u)
                if prev - e <= tol * max(abs(prev), 1e-300):
                    break
                prev = e
        return np.angle(u)

    def energy(self, vertices: np.ndarray, angles: np.ndarray | None = None) -> float:
        """Eq. 2 for deformed ``vertices`` (n,2); with ``angles`` None, at the best rotations.

        This one function scores every solver (ours, Open3D, libigl) in ``ropotter bench arap``.
        """
        z = self._complex(vertices)
        if angles is None:
            angles = self.best_angles(vertices)
        return self._energy(z, np.exp(1j * np.asarray(angles, dtype=float)))

    def _complex(self, vertices: np.ndarray) -> np.ndarray:
        v = _as_points2d("vertices", vertices)
        if v.shape[0] != self.n:
            raise ValueError(f"vertices must have {self.n} rows, got {v.shape[0]}")
        return v[:, 0] + 1j * v[:, 1]

    # ----------------------------------------------------------------- global step
    def _factor(self, fixed: np.ndarray) -> tuple:
        """Banded Cholesky factor of L_ff (free vertices in RCM order), cached per constraint set."""
        key = fixed.tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        is_fixed = np.zeros(self.n, dtype=bool)
        is_fixed[fixed] = True
        free = self._rcm[~is_fixed[self._rcm]]  # free vertices in bandwidth-reducing order
        where = np.full(self.n, -1, dtype=np.int64)
        where[free] = np.arange(free.size)
        r, c, d = self._L_lower
        keep = ~(is_fixed[r] | is_fixed[c])
        pi, pj = where[r[keep]], where[c[keep]]
        swap = pi < pj
        pi, pj = np.where(swap, pj, pi), np.where(swap, pi, pj)
        ab = np.zeros((int((pi - pj).max()) + 1, free.size))
        ab[pi - pj, pj] = d[keep]
        try:
            chol = cholesky_banded(ab, lower=True)
        except np.linalg.LinAlgError as e:  # a free part of the mesh attached to no constraint
            raise ValueError(f"ARAP system is not positive definite for this constraint set: {e}") from e
        self.factorisations += 1
        entry = (chol, free, self._M1[free])
        self._cache[key] = entry
        if len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return entry

    def _check_fixed(self, fixed_idx: np.ndarray, fixed_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.asarray(fixed_idx)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError("fixed_idx must be a non-empty 1-D array of vertex indices")
        pos = _as_points2d("fixed_pos", fixed_pos)
        if pos.shape[0] != idx.size:
            raise ValueError(f"fixed_pos has {pos.shape[0]} rows for {idx.size} fixed_idx")
        if idx.min() < 0 or idx.max() >= self.n:
            raise ValueError(f"fixed_idx must lie in 0..{self.n - 1}")
        order = np.argsort(idx, kind="stable")
        idx, pos = idx[order].astype(np.int64), pos[order]
        if np.any(np.diff(idx) == 0):
            raise ValueError("fixed_idx contains duplicate vertices")
        return idx, pos

    def solve_sliding(
        self,
        fixed_idx: np.ndarray,
        fixed_pos: np.ndarray,
        slide_idx: np.ndarray,
        slide_normal: np.ndarray,
        slide_offset: np.ndarray,
        weight: float | np.ndarray = 100.0,
        init: np.ndarray | None = None,
        init_angles: np.ndarray | None = None,
        max_iter: int = 30,
        tol: float = 1e-5,
        sweeps: int = 1,
        no_flip: bool = False,
        scale: np.ndarray | None = None,
    ) -> ArapSolution:
        """``solve`` plus sliding constraints: vertex k of ``slide_idx`` is held on the line
        n_k . x = d_k by the penalty ``weight_k * (n_k . x_k - d_k)^2`` (``weight`` a scalar or one per
        constraint) and may slide along it.

        This is how the fit lets the mesh's surface follow an observed surface without pinning each
        vertex to one observed point, so ARAP can spread a growing wall's stretch along it. The
        penalty mixes the x and z of a vertex, so the global step is a real 2n system (free vertices in
        RCM order, x and z interleaved: banded again), factored once per call. ``energies`` are Eq. 2
        plus the penalty, the objective this solve decreases.

        ``no_flip``: a backtracking line search in the global step. The step from the previous
        positions is halved (up to 8 times, then not taken) until no triangle that was positively
        oriented before it inverts. The global objective is a convex quadratic in the positions, so a
        shortened step towards its minimiser still lowers it and the energy stays non-increasing.

        ``scale`` (n,) > 0: cell k's rest shape is M0's scaled by s_k (its spokes s_k (X_k - X_j)), so a
        cell may grow or shrink by a prescribed factor and stay otherwise rigid; the local step is
        unchanged in form (u_k = normalise(s_k c_k + sum_l s_kl u_l)), the global right-hand side takes
        s_k u_k for u_k. The estimator uses it for clay's volume (``MeshEstimatorConfig.volume_scale``).
        """
        idx, pos = self._check_fixed(fixed_idx, fixed_pos)
        sidx = np.asarray(slide_idx, dtype=np.int64).ravel()
        nrm = _as_points2d("slide_normal", slide_normal)
        off = np.asarray(slide_offset, dtype=float).ravel()
        if not (len(sidx) == len(nrm) == len(off)):
            raise ValueError("slide_idx, slide_normal and slide_offset must have the same length")
        weight = np.broadcast_to(np.asarray(weight, dtype=float), off.shape)
        if not np.all(np.isfinite(off)) or not (np.all(np.isfinite(weight)) and np.all(weight > 0)):
            raise ValueError("slide_offset must be finite and weight positive")
        if len(sidx) and (sidx.min() < 0 or sidx.max() >= self.n):
            raise ValueError(f"slide_idx must lie in 0..{self.n - 1}")
        if np.isin(sidx, idx).any():
            raise ValueError("a vertex cannot be both fixed and sliding")
        if max_iter < 1 or sweeps < 1:
            raise ValueError("max_iter and sweeps must be >= 1")
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)

        z = self._z0.copy() if init is None else self._complex(init).copy()
        zc = pos[:, 0] + 1j * pos[:, 1]
        z[idx] = zc
        is_fixed = np.zeros(self.n, dtype=bool)
        is_fixed[idx] = True
        free = self._rcm[~is_fixed[self._rcm]]
        nf = free.size
        where = np.full(self.n, -1, dtype=np.int64)
        where[free] = np.arange(nf)
        r, c, d = self._L_lower
        keep = ~(is_fixed[r] | is_fixed[c])
        pi, pj = where[r[keep]], where[c[keep]]
        swap = pi < pj
        pi, pj = np.where(swap, pj, pi), np.where(swap, pi, pj)
        ab = np.zeros((2 * int((pi - pj).max()) + 2, 2 * nf))
        ab[2 * (pi - pj), 2 * pj] = d[keep]
        ab[2 * (pi - pj), 2 * pj + 1] = d[keep]
        sp_ = where[sidx]
        np.add.at(ab[0], 2 * sp_, weight * nrm[:, 0] ** 2)
        np.add.at(ab[0], 2 * sp_ + 1, weight * nrm[:, 1] ** 2)
        np.add.at(ab[1], 2 * sp_, weight * nrm[:, 0] * nrm[:, 1])
        try:
            chol = cholesky_banded(ab, lower=True)
        except np.linalg.LinAlgError as e:
            raise ValueError(f"ARAP system is not positive definite for this constraint set: {e}") from e
        pen = np.zeros(2 * nf)
        np.add.at(pen, 2 * sp_, weight * nrm[:, 0] * off)  # a vertex may carry several lines
        np.add.at(pen, 2 * sp_ + 1, weight * nrm[:, 1] * off)
        zfix = np.zeros(self.n, dtype=np.complex128)
        zfix[idx] = zc
        Lzc = (self._L_fast @ zfix)[free]
        M1f = self._M1[free]

        def penalty(zz: np.ndarray) -> float:
            g = nrm[:, 0] * zz[sidx].real + nrm[:, 1] * zz[sidx].imag - off
            return float(weight @ (g * g))

        u = None if init_angles is None else np.exp(1j * np.asarray(init_angles, dtype=float))
        if u is not None and u.shape != (self.n,):
            raise ValueError(f"init_angles must have shape ({self.n},)")
        i, j, A_abs, we0c = self._i, self._j, self._A_abs, self._we0c
        dz = z[i] - z[j]
        cc = A_abs @ (dz * we0c)
        K0 = None
        if scale is not None:
            scale = np.asarray(scale, dtype=float).ravel()
            if scale.shape != (self.n,) or not (np.all(np.isfinite(scale)) and np.all(scale > 0)):
                raise ValueError(f"scale must be {self.n} positive finite cell scales, got shape {scale.shape}")
            e02 = self.weights * (self._e0.real**2 + self._e0.imag**2)
            K0 = float(e02 @ (scale[i] ** 2 + scale[j] ** 2))

        def local(cc: np.ndarray, u: np.ndarray | None) -> np.ndarray:
            return self._local(cc if scale is None else scale * cc, u, sweeps)

        def objective(dz: np.ndarray, cc: np.ndarray, u: np.ndarray, zz: np.ndarray) -> float:
            return self._energy_fast(dz, cc, u, scale, K0) + penalty(zz)

        u = local(cc, u)
        energies = [objective(dz, cc, u, z)]
        converged = False
        it = 0
        rhs = np.empty(2 * nf)
        F = self.faces
        while not converged and it < max_iter:
            it += 1
            a = u if scale is None else scale * u
            b = a[free] * M1f + (self._M_fast @ a)[free] - Lzc
            rhs[0::2] = b.real
            rhs[1::2] = b.imag
            X = cho_solve_banded((chol, True), rhs + pen, check_finite=False)
            znew = X[0::2] + 1j * X[1::2]
            if no_flip:
                ok_before = _signed_area2(z, F) > 0
                zold = z[free].copy()
                step = znew - zold
                alpha = 1.0
                for _ in range(9):
                    z[free] = zold + alpha * step
                    if not np.any(ok_before & (_signed_area2(z, F) <= 0)):
                        break
                    alpha = 0.5 * alpha if alpha > 1 / 128 else 0.0
                else:
                    z[free] = zold
            else:
                z[free] = znew
            dz = z[i] - z[j]
            cc = A_abs @ (dz * we0c)
            u = local(cc, u)
            e = objective(dz, cc, u, z)
            prev = energies[-1]
            energies.append(e)
            converged = (tol > 0 and prev - e <= tol * prev) or e <= 1e-14 * energies[0]
        return ArapSolution(np.column_stack([z.real, z.imag]), np.angle(u), np.asarray(energies), it, converged)

    def solve(
        self,
        fixed_idx: np.ndarray,
        fixed_pos: np.ndarray,
        init: np.ndarray | None = None,
        init_angles: np.ndarray | None = None,
        max_iter: int = 30,
        tol: float = 1e-5,
        sweeps: int = 1,
    ) -> ArapSolution:
        """Deform M0 so that vertices ``fixed_idx`` sit at ``fixed_pos`` (k,2), as rigidly as possible.

        ``init`` (n,2) warm-starts the positions (default: the rest shape), ``init_angles`` the
        rotations; ``sweeps`` is the number of colour sweeps of the coupled local step per iteration.
        """
        idx, pos = self._check_fixed(fixed_idx, fixed_pos)
        if max_iter < 1 or sweeps < 1:
            raise ValueError("max_iter and sweeps must be >= 1")

        z = self._z0.copy() if init is None else self._complex(init).copy()
        zc = pos[:, 0] + 1j * pos[:, 1]
        z[idx] = zc
        chol, free, M1f = self._factor(idx)
        zfix = np.zeros(self.n, dtype=np.complex128)
        zfix[idx] = zc
        Lzc = (self._L_fast @ zfix)[free]

        u = None if init_angles is None else np.exp(1j * np.asarray(init_angles, dtype=float))
        if u is not None and u.shape != (self.n,):
            raise ValueError(f"init_angles must have shape ({self.n},)")
        i, j, A_abs, we0c = self._i, self._j, self._A_abs, self._we0c
        dz = z[i] - z[j]
        c = A_abs @ (dz * we0c)
        u = self._local(c, u, sweeps)
        energies = [self._energy_fast(dz, c, u)]
        converged = energies[0] <= 1e-300  # already at a rigid image of M0
        it = 0
        while not converged and it < max_iter:
            it += 1
            rhs = u[free] * M1f + (self._M_fast @ u)[free] - Lzc
            sol = cho_solve_banded((chol, True), np.column_stack([rhs.real, rhs.imag]), check_finite=False)
            z[free] = sol[:, 0] + 1j * sol[:, 1]
            dz = z[i] - z[j]
            c = A_abs @ (dz * we0c)
            u = self._local(c, u, sweeps)
            e = self._energy_fast(dz, c, u)
            prev = energies[-1]
            energies.append(e)
            converged = (tol > 0 and prev - e <= tol * prev) or e <= 1e-14 * energies[0]
        return ArapSolution(
            vertices=np.column_stack([z.real, z.imag]),
            angles=np.angle(u),
            energies=np.asarray(energies),
            iterations=it,
            converged=converged,
        )
