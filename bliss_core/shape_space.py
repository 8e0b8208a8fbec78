"""PCA body shape space B_PCA (step 1 of a BLiSS round): mean + K orthonormal components, in canonical pose.

A registration X (V, 3) is flattened to a row x of length D = 3V in vertex-major order (x[3 * v + c] =
X[v, c]). With N registrations stacked as rows of the (N, D) matrix, the centred data Xc = X - mean has the
thin SVD Xc = U S Vt; the shape space keeps the first K rows of Vt (`components`) and their standard
deviations S / sqrt(N - 1) (`stddev`).

Shape coefficients (`betas`) are whitened: beta_k = <x - mean, component_k> / stddev_k, so each beta has
unit variance over the training set and a beta of 2 is two standard deviations along that component;
`reconstruct` inverts it: X = mean + sum_k beta_k * stddev_k * component_k.

Fitting, in numbered steps (`fit_shape_space`), with M = K + 10 working directions:
1. mean over the N registrations (float64).
2. Gram matrix G = Xc Xc^T (N x N), accumulated over column blocks so no full float64 copy of the centred
   data exists (4,000 x 20,700 would be 660 MB). From N >= 1,000 it is accumulated in float32 (half the
   time); the next step removes that rounding.
3. top-M eigenvectors of G (ARPACK for M << N, dense LAPACK otherwise).
4. one float64 subspace iteration Q <- orth(Xc Xc^T Q) (one pass over the data), then Rayleigh-Ritz: the
   SVD of B = Q^T Xc (M x D) gives exactly orthonormal components and their singular values, to the accuracy
   of a float64 SVD (the iteration removes the float32 Gram's rounding; figures in docs/BENCHMARKS.md). At
   full rank (K = N - 1) Q spans all of Xc, so the round trip is exact to float64 rounding.
5. keep the top K; sign convention: the largest-magnitude entry of each component is positive.

`version` is a content hash (first 16 hex digits of the sha256 of the arrays and n_train): identical spaces
share it, save/load keeps it, and `load_shape_space` rejects a file whose content no longer matches it.

Dimension letters: N training registrations, V vertices, D = 3V, K components, B batch.
"""

from __future__ import annotations

import hashlib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.sparse.linalg

from bliss_core.errors import BlissError, ConfigError

__all__ = [
    "FORMAT_VERSION",
    "ShapeSpace",
    "ShapeSpaceError",
    "Widening",
    "fit_shape_space",
    "fit_shape_space_without",
    "load_shape_space",
    "project",
    "reconstruct",
    "save_shape_space",
    "widen_shape_space",
]

FORMAT_NAME = "bliss-shape-space"
FORMAT_VERSION = 1
_ARRAYS = ("mean", "components", "stddev", "explained_variance_ratio")
_RANK_RTOL = 1e-6  # singular values below this fraction of the largest are numerically zero (Gram trick)
_BLOCK_BYTES = 128 << 20  # float64 working block for the passes over the data
_OVERSAMPLE = 10  # extra directions carried through the refinement
_REFINE_STEPS = 1  # float64 subspace iterations after the (float32) Gram eigenvectors
_F32_GRAM_MIN_N = 1000  # from this many registrations the Gram matrix is accumulated in float32


class ShapeSpaceError(BlissError, ValueError):
    """A shape-space file or object is malformed, of an unknown format, or fails its content hash."""


def _content_version(mean, components, stddev, evr, n_train: int) -> str:
    h = hashlib.sha256()
    h.update(f"{FORMAT_NAME}/{FORMAT_VERSION};n_train={int(n_train)}".encode())
    for name, arr in zip(_ARRAYS, (mean, components, stddev, evr)):
        a = np.ascontiguousarray(arr, dtype="<f8")
        h.update(f";{name}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _frozen_copy(arr, name: str, ndim: int) -> np.ndarray:
    a = np.array(arr, dtype=np.float64, copy=True, order="C")
    if a.ndim != ndim:
        raise ShapeSpaceError(f"ShapeSpace.{name} must have {ndim} dimension(s), got shape {a.shape}.")
    if not np.isfinite(a).all():
        raise ShapeSpaceError(f"ShapeSpace.{name} holds NaN or infinite values.")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ShapeSpace:
    """A PCA shape space. Arrays are float64 read-only copies; construction validates them.

    If `version` is given it must match the content hash (else ShapeSpaceError); if empty it is computed.
    """

    mean: np.ndarray
    """(V, 3) mean registration, metres, canonical pose."""
    components: np.ndarray
    """(K, 3V) orthonormal rows (principal directions), vertex-major flattening of (V, 3)."""
    stddev: np.ndarray
    """(K,) standard deviation of the training data along each component, metres, descending."""
    explained_variance_ratio: np.ndarray
    """(K,) share of the training data's total variance along each component (sums to <= 1)."""
    n_train: int
    """N, the number of registrations the space was fitted on."""
    version: str = ""
    """Content hash: first 16 hex digits of the sha256 of the arrays and n_train."""

    def __post_init__(self):
        mean = _frozen_copy(self.mean, "mean", 2)
        comps = _frozen_copy(self.components, "components", 2)
        std = _frozen_copy(self.stddev, "stddev", 1)
        evr = _frozen_copy(self.explained_variance_ratio, "explained_variance_ratio", 1)
        if mean.shape[1] != 3 or mean.shape[0] < 1:
            raise ShapeSpaceError(f"ShapeSpace.mean must have shape (V, 3), got {mean.shape}.")
        k = comps.shape[0]
        if comps.shape[1] != mean.size or k < 1:
            raise ShapeSpaceError(f"ShapeSpace.components must have shape (K, {mean.size}) for V = "
                                  f"{mean.shape[0]}, got {comps.shape}.")
        if std.shape != (k,) or evr.shape != (k,):
            raise ShapeSpaceError(f"ShapeSpace.stddev and explained_variance_ratio must have shape ({k},), got "
                                  f"{std.shape} and {evr.shape}.")
        if not (std > 0).all():
            raise ShapeSpaceError("ShapeSpace.stddev must be positive (whitened betas divide by it).")
        n_train = int(self.n_train)
        if n_train < k + 1:
            raise ShapeSpaceError(f"ShapeSpace.n_train = {n_train} is too small for K = {k} components.")
        version = _content_version(mean, comps, std, evr, n_train)
        if self.version and self.version != version:
            raise ShapeSpaceError(f"ShapeSpace content does not match its version: stored {self.version!r}, "
                                  f"content hash {version!r}; the arrays were modified or corrupted.")
        for name, value in (("mean", mean), ("components", comps), ("stddev", std),
                            ("explained_variance_ratio", evr), ("n_train", n_train), ("version", version)):
            object.__setattr__(self, name, value)

    @property
    def n_components(self) -> int:
        """K."""
        return int(self.components.shape[0])

    @property
    def n_verts(self) -> int:
        """V."""
        return int(self.mean.shape[0])

    def __repr__(self) -> str:
        return (f"ShapeSpace(V={self.n_verts}, K={self.n_components}, n_train={self.n_train}, "
                f"explained={float(self.explained_variance_ratio.sum()):.3f}, version={self.version!r})")


# ----------------------------------------------------------------------------------------------------
# Fitting


def _check_training(verts) -> np.ndarray:
    try:
        x = np.asarray(verts)
    except Exception as exc:
        raise ConfigError(f"verts must be an array of shape (N, V, 3); could not convert it: {exc}") from None
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise ConfigError(f"verts must hold real numbers, got dtype {x.dtype}.")
    if x.ndim != 3 or x.shape[2] != 3 or x.shape[1] < 1:
        raise ConfigError(f"verts must have shape (N, V, 3) (N registrations in template topology), got "
                          f"shape {x.shape}.")
    if x.shape[0] < 2:
        raise ConfigError(f"a shape space needs at least 2 registrations, got {x.shape[0]}.")
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    bad = ~np.isfinite(x).all(axis=(1, 2))
    if bad.any():
        raise ConfigError(f"registrations {np.flatnonzero(bad)[:10].tolist()} hold NaN or infinite coordinates; "
                          "drop them before fitting.")
    return x


def _top_eigvecs(g: np.ndarray, k: int) -> np.ndarray:
    """(N, k) eigenvectors of the symmetric PSD matrix g for its k largest eigenvalues, descending."""
    n = g.shape[0]
    if n > 500 and k < n // 10:
        try:
            v0 = np.full(n, 1.0 / np.sqrt(n))  # fixed start vector: deterministic
            w, u = scipy.sparse.linalg.eigsh(g, k=k, which="LA", tol=0.0, v0=v0)
        except scipy.sparse.linalg.ArpackError:
            w, u = scipy.linalg.eigh(g, subset_by_index=[n - k, n - 1])
    else:
        w, u = scipy.linalg.eigh(g, subset_by_index=[n - k, n - 1])
    return u[:, np.argsort(w)[::-1]]


def _centred_blocks(flat: np.ndarray, mean: np.ndarray, dtype, row_scale: np.ndarray | None = None):
    """Yield the centred data Xc = flat - mean in column blocks (N, blk) of `dtype`, left to right, each row
    times `row_scale` (N,) when given."""
    n, d = flat.shape
    block = max(1, _BLOCK_BYTES // (8 * n))
    for s in range(0, d, block):
        xc = (flat[:, s:s + block] - mean[s:s + block]).astype(dtype, copy=False)
        yield xc if row_scale is None else xc * row_scale[:, None].astype(dtype)


def _check_weights(weights, n: int) -> np.ndarray | None:
    if weights is None:
        return None
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any():
        raise ConfigError(f"weights must be {n} finite non-negative numbers, one per registration, got shape "
                          f"{w.shape}" + ("" if w.shape != (n,) else f" with values {w.min():g}..{w.max():g}"))
    if not w.sum() > 1:
        raise ConfigError(f"the weights of the registrations sum to {w.sum():g}; they must sum to more than 1")
    return w


def fit_shape_space(verts, k: int = 11, weights=None) -> ShapeSpace:
    """PCA of N registrations: mean + the top-k principal components.

    Args:
        verts: (N, V, 3) registrations in template topology, canonical pose, metres (float32 or float64;
            never modified).
        k: number of components, 1 <= k <= min(N - 1, 3V) (the paper uses 11).
        weights: (N,) non-negative weight of each registration (None: all 1): a weighted mean and scatter,
            so that weight 2 counts a registration as two copies of it (stddev over sum(weights) - 1).
    Returns:
        ShapeSpace with k components.
    Raises:
        ConfigError: bad shape, NaN, too few registrations for k, or data spanning fewer than k directions.
    """
    x = _check_training(verts)
    n, v = x.shape[0], x.shape[1]
    d = 3 * v
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ConfigError(f"k must be a positive integer number of components, got {k!r}.")
    k = int(k)
    if k > n - 1:
        raise ConfigError(f"k = {k} components need at least k + 1 = {k + 1} registrations, got N = {n}; use "
                          f"k <= {n - 1} or add registrations.")
    if k > d:
        raise ConfigError(f"k = {k} exceeds the dimension 3V = {d} of the registrations.")
    flat = x.reshape(n, d)  # (N, D) vertex-major; a view for contiguous input
    m = min(k + _OVERSAMPLE, n - 1, d)  # working subspace: k plus a margin, for the refinement
    w = _check_weights(weights, n)
    scale = None if w is None else np.sqrt(w)  # rows of the centred data times sqrt(w): the weighted scatter

    # 1. mean
    mean = flat.mean(axis=0, dtype=np.float64) if w is None else (w @ flat) / w.sum()  # (D,)
    # 2. Gram matrix G = Xc Xc^T (N, N), float32 for large N (then refined in float64 below)
    gram_dtype = np.float32 if n >= _F32_GRAM_MIN_N else np.float64
    gram = np.zeros((n, n))
    for xc in _centred_blocks(flat, mean, gram_dtype, scale):
        gram += xc @ xc.T
    # 3. top-m eigenvectors of G = left singular vectors of Xc
    q = _top_eigvecs(gram, m)  # (N, m)
    del gram
    # 4. float64 refinement: subspace iteration Q <- orth(G Q) with G applied as Xc (Xc^T Q), one pass each
    for _ in range(_REFINE_STEPS):
        y = np.zeros((n, m))
        for xc in _centred_blocks(flat, mean, np.float64, scale):
            y += xc @ (xc.T @ q)  # (N, blk) @ (blk, m)
        q, _ = np.linalg.qr(y)
    #    then Rayleigh-Ritz: B = Q^T Xc (m, D) and its SVD
    b = np.empty((m, d))
    total_var = 0.0
    col = 0
    for xc in _centred_blocks(flat, mean, np.float64, scale):
        b[:, col:col + xc.shape[1]] = q.T @ xc
        total_var += float(np.einsum("ij,ij->", xc, xc))
        col += xc.shape[1]
    _, sing, comps = np.linalg.svd(b, full_matrices=False)  # sing (m,), comps (m, D) orthonormal rows
    sing, comps = sing[:k], comps[:k]
    if not sing[0] > 0:
        raise ConfigError("all registrations are identical: there is no shape variation to model.")
    rank = int((sing > _RANK_RTOL * sing[0]).sum())
    if rank < k:
        raise ConfigError(f"the {n} registrations span only {rank} independent shape direction(s), fewer than "
                          f"k = {k}; use k <= {rank} or add more varied registrations.")
    # 5. sign convention: largest-|entry| of each component positive
    pivot = comps[np.arange(k), np.abs(comps).argmax(axis=1)]
    comps = comps * np.where(pivot < 0, -1.0, 1.0)[:, None]

    return ShapeSpace(
        mean=mean.reshape(v, 3),
        components=comps,
        stddev=sing / np.sqrt((n if w is None else w.sum()) - 1),
        explained_variance_ratio=sing**2 / total_var,
        n_train=n,
    )


def fit_shape_space_without(verts, index: int, k: int = 11, weights=None) -> ShapeSpace:
    """`fit_shape_space` of the registrations `verts` (N, V, 3) but the one at `index` (leave-one-out: a space
    that has not seen it), with min(k, N - 2) components; weights (N,) as there, or None."""
    keep = np.arange(len(verts)) != index
    return fit_shape_space(np.asarray(verts)[keep].astype(np.float64), k=min(k, int(keep.sum()) - 1),
                           weights=None if weights is None else np.asarray(weights)[keep])


def widen_shape_space(space: ShapeSpace, verts, k: int) -> ShapeSpace:
    """`space` with up to `k` more components after its own: the principal directions of what it misses of
    registrations `verts` (N, V, 3) it was not fitted on (a round's R_DEFORM, for the final fit).

    Each registration's residual r = x - reconstruct(space, project(space, x)) is orthogonal to the space's
    components. The SVD of the (N, D) residuals, not centred (their mean is a direction the space misses
    too), gives the new components and, as their stddev, the residuals' RMS along each, so that whitened
    coefficients along them have the data's spread. min(k, N, rank of the residuals) components are added;
    their explained_variance_ratio entries are shares of the registrations' total variance about the space's
    mean; n_train counts both sets. k = 0 or N = 0 returns `space` itself."""
    return Widening(space, verts, k).space()


class Widening:
    """`widen_shape_space(space, verts, k)`, and the same with any one of `verts` left out (`space(without=i)`:
    the final-fit space of a cross-fitted registration, `calibration`), from one pass over the data.

    The residuals' SVD comes from their Gram matrix G = R R^T (N, N), computed once: leaving registration i out
    drops row and column i of G. The top eigenvectors Q of that Gram matrix span the leading left singular
    vectors, and the SVD of the small Q^T R (as `fit_shape_space`'s Rayleigh-Ritz step) gives orthonormal
    components and their singular values to float64 accuracy: N widenings cost one N x D product and N small
    eigenproblems instead of N SVDs of (N - 1, D) (at N = 500, 0.17 s instead of 2.8-4.5 s each:
    benchmarks/bm_widening.py)."""

    def __init__(self, space: ShapeSpace, verts, k: int):
        x = np.asarray(verts, np.float64)
        if x.ndim != 3 or x.shape[1:] != space.mean.shape:
            raise ConfigError(f"verts must have shape (N, {space.n_verts}, 3) to widen the shape space, got "
                              f"{x.shape}.")
        if k < 0:
            raise ConfigError(f"k must be a non-negative number of components, got {k!r}.")
        self.base, self.k = space, int(k)
        flat = x.reshape(len(x), 3 * space.n_verts)
        self.residuals = (x - reconstruct(space, project(space, x))).reshape(flat.shape) if len(x) else flat  # (N, D)
        self.gram = self.residuals @ self.residuals.T  # (N, N)
        self.sq_norms = ((flat - space.mean.reshape(-1)) ** 2).sum(axis=1)  # (N,) about the space's mean

    def space(self, without: int | None = None) -> ShapeSpace:
        """The widened space from all the registrations, or from all but the one at index `without`."""
        rows = np.arange(len(self.residuals))
        if without is not None:
            if not 0 <= without < len(rows):
                raise ConfigError(f"without must index one of the {len(rows)} registrations, got {without!r}.")
            rows = rows[rows != without]
        n = len(rows)
        if self.k == 0 or n == 0:
            return self.base
        m = min(self.k + _OVERSAMPLE, n)
        q = np.zeros((len(self.residuals), m))  # (N, m), zero in the row left out: no copy of the residuals
        q[rows] = _top_eigvecs(self.gram[np.ix_(rows, rows)], m)
        _, sing, comps = np.linalg.svd(q.T @ self.residuals, full_matrices=False)  # (m,), (m, D)
        keep = min(self.k, int((sing > _RANK_RTOL * sing[0]).sum()) if sing[0] > 0 else 0)
        if keep == 0:
            return self.base
        total_var = float(self.sq_norms[rows].sum())
        base = self.base
        return ShapeSpace(
            mean=base.mean,
            components=np.concatenate([base.components, comps[:keep]]),
            stddev=np.concatenate([base.stddev, sing[:keep] / np.sqrt(n)]),
            explained_variance_ratio=np.concatenate([base.explained_variance_ratio, sing[:keep] ** 2 / total_var]),
            n_train=base.n_train + n,
        )


# ----------------------------------------------------------------------------------------------------
# Projection and reconstruction


def project(space: ShapeSpace, verts) -> np.ndarray:
    """Whitened shape coefficients of registrations: beta_k = <x - mean, component_k> / stddev_k.

    Args:
        space: the shape space.
        verts: (V, 3) or (B, V, 3) registrations in template topology, canonical pose, metres.
    Returns:
        betas: (K,) or (B, K), in units of each component's standard deviation (orthogonal projection onto
        the space; `reconstruct(space, project(space, X))` is the closest point of the space to X).
    """
    x = np.asarray(verts)
    if x.shape[-2:] != space.mean.shape or x.ndim not in (2, 3):
        raise ConfigError(f"verts must have shape {space.mean.shape} or (B, {space.n_verts}, 3) to match the "
                          f"shape space, got {x.shape}.")
    if not np.isfinite(x).all():
        raise ConfigError("verts hold NaN or infinite coordinates.")
    flat = x.reshape(-1, space.mean.size).astype(np.float64) - space.mean.reshape(-1)  # (B, D) centred
    # betas[b, k] = sum_d flat[b, d] * components[k, d] / stddev[k]
    betas = (flat @ space.components.T) / space.stddev
    return betas[0] if x.ndim == 2 else betas


def reconstruct(space: ShapeSpace, betas) -> np.ndarray:
    """Registrations from whitened coefficients: X = mean + sum_k beta_k * stddev_k * component_k.

    Args:
        space: the shape space.
        betas: (K,) or (B, K).
    Returns:
        (V, 3) or (B, V, 3) vertices in metres.
    """
    bt = np.asarray(betas, dtype=np.float64)
    if bt.ndim not in (1, 2) or bt.shape[-1] != space.n_components:
        raise ConfigError(f"betas must have shape ({space.n_components},) or (B, {space.n_components}), got "
                          f"{bt.shape}.")
    if not np.isfinite(bt).all():
        raise ConfigError("betas hold NaN or infinite values.")
    # flat[b, d] = mean[d] + sum_k betas[b, k] * stddev[k] * components[k, d]
    flat = space.mean.reshape(-1) + (bt.reshape(-1, space.n_components) * space.stddev) @ space.components
    out = flat.reshape(-1, space.n_verts, 3)  # (B, V, 3)
    return out[0] if bt.ndim == 1 else out


# ----------------------------------------------------------------------------------------------------
# Files


def save_shape_space(space: ShapeSpace, path) -> Path:
    """Write `space` to `path` (.npz, uncompressed, float64), atomically (temp file + rename). Returns path."""
    if not isinstance(space, ShapeSpace):
        raise ConfigError(f"space must be a ShapeSpace, got {type(space).__name__}.")
    from bliss_core.tables import atomic_open

    path = Path(path)
    with atomic_open(path) as fh:
        np.savez(
            fh,
            format=np.array(FORMAT_NAME),
            format_version=np.array(FORMAT_VERSION),
            mean=space.mean,
            components=space.components,
            stddev=space.stddev,
            explained_variance_ratio=space.explained_variance_ratio,
            n_train=np.array(space.n_train),
            version=np.array(space.version),
        )
    return path


def load_shape_space(path) -> ShapeSpace:
    """Read a shape space written by `save_shape_space`, verifying its format and content hash.

    Raises:
        FileNotFoundError: no file at `path`.
        ShapeSpaceError: not a shape-space file, an unsupported format version, missing arrays, or content
            that does not match the stored version hash (tampered or corrupted).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no shape-space file at {path}; fit one first (fit_shape_space + "
                                "save_shape_space) or check the workspace path.")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {name: z[name] for name in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise ShapeSpaceError(f"{path} is not a readable .npz shape-space file ({exc}); re-create it with "
                              "save_shape_space.") from None
    fmt = str(data.get("format", ""))
    if fmt != FORMAT_NAME:
        raise ShapeSpaceError(f"{path} is not a shape-space file (format {fmt!r}, expected {FORMAT_NAME!r}).")
    try:
        fver = int(data["format_version"])
    except (KeyError, TypeError, ValueError):
        raise ShapeSpaceError(f"{path} has no valid format_version.") from None
    if fver != FORMAT_VERSION:
        raise ShapeSpaceError(f"{path} has shape-space format version {fver}; this code reads version "
                              f"{FORMAT_VERSION}. Re-fit the shape space or use a matching release.")
    missing = [name for name in (*_ARRAYS, "n_train", "version") if name not in data]
    if missing:
        raise ShapeSpaceError(f"{path} lacks {missing}; the file is incomplete, re-create it.")
    stored = str(data["version"])
    if not stored:
        raise ShapeSpaceError(f"{path} has an empty version hash; re-create it with save_shape_space.")
    try:
        return ShapeSpace(
            mean=data["mean"],
            components=data["components"],
            stddev=data["stddev"],
            explained_variance_ratio=data["explained_variance_ratio"],
            n_train=int(data["n_train"]),
            version=stored,
        )
    except ShapeSpaceError as exc:
        raise ShapeSpaceError(f"{path}: {exc}") from None
