"""Generic shape spaces (the paper's Table 3): a PCA of random Anny bodies, fitted to eval scans beside BLiSS's.

The paper fits the shape spaces of SMPL, STAR and GHUM (3,800 to 64,000 registrations) to its eval scans and
compares them with BLiSS's final space (200 manual registrations and the registrations it accepted). Our
stand-in for such an off-the-shelf space is what a user of a generic body model would build from Anny: a PCA
(`shape_space.fit_shape_space`) of N random bodies, N in the thousands.

The bodies (`GenericSpaceSpec`, `sample_generic_bodies`):
- phenotypes from Anny's own distribution: `anny.shape_distribution.SimpleShapeDistribution` as anny ships it,
  morphological age U[0, 90] y (`anny_body.ANNY_AGES`: children and the old included), gender U[0, 1], height,
  weight, muscle and proportions from its WHO-calibrated Beta distributions given age. The synthetic
  collections draw from the same distribution restricted to adults, U[18, 65] y (`anny_body.ADULT_AGES`);
  `ages` chooses;
- with local changes: U[-0.5, 0.5], each right-side change tied to its left partner (`AnnyBodies.sample_shapes`).
  Anny ships no distribution of its local changes; this is the one the collections use, the natural-looking one
  of notes/anny.md. Without local changes (scale 0): phenotypes only; the phenotypes of a seed are the same
  either way;
- a seed of their own (`GENERIC_SEED`), not a collection's, so the generic bodies are not the eval bodies;
- in the canonical T-pose of `AnnyBodies.canonical` (root joint at the origin), mapped to template topology by
  `template.from_anny`: exactly how `synth` makes the truths, so a truth and a generic shape compare directly.

Spaces are cached on disk (`generic_spaces`), one .npz per space under `default_cache_dir()`, named by a key over
everything they depend on: the spec, k, the installed anny version, the template's content and its map from
Anny, and `FORMAT`.

Fitting a space to scans (`fit_spaces_to_scans`) is the per-scan path of a round without a deformer: g (pose and
shape coefficients), then the final fit (pose, coefficients, smooth canonical offsets), `register.register_points`
with `deformer = "none"`; the same settings for every space, BLiSS's included. Results are rows of a Parquet
file, keyed by the space's version, the settings, the template and the scan's digest, written after each scan:
an interrupted run does not redo what is there.

Dimension letters: N bodies, V vertices, K components.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from bliss_core.anny_body import ANNY_AGES
from bliss_core.config import BlissConfig
from bliss_core.errors import ConfigError
from bliss_core.shape_space import ShapeSpace, fit_shape_space, load_shape_space, project, reconstruct, \
    save_shape_space
from bliss_core.template import Template

__all__ = ["FORMAT", "GENERIC_SEED", "GenericSpaceSpec", "default_cache_dir", "fit_spaces_to_scans", "generic_spaces",
           "pca_only_model", "sample_generic_bodies", "space_key", "summarize_fits", "template_bodies"]

FORMAT = 1
"""Version of how generic bodies are made; part of every cache key."""
GENERIC_SEED = 900_001
"""Seed of the generic bodies, far from the collections' seeds (0 by default, small integers in tests)."""
DEFAULT_BODIES = 4000
"""Bodies per generic space: both variants (with and without local changes, k = 11 and 30) build in about 3.5
minutes on one core (70-100 s of Anny and 15 s of PCA each; 1.7 GB of memory at most); docs/BENCHMARKS.md."""


@dataclass(frozen=True)
class GenericSpaceSpec:
    """The random Anny bodies of a generic shape space (module doc)."""

    n_bodies: int = DEFAULT_BODIES
    """N, the number of random bodies."""
    local_change_scale: float = 0.5
    """Local changes U[-s, s] (symmetric); 0: phenotypes only."""
    ages: tuple[float, float] = ANNY_AGES
    """Morphological ages (years) drawn uniformly: Anny's own (0, 90) by default; (18, 65) as the collections."""
    seed: int = GENERIC_SEED

    def __post_init__(self):
        if isinstance(self.n_bodies, bool) or not isinstance(self.n_bodies, (int, np.integer)) or self.n_bodies < 3:
            raise ConfigError(f"a generic space needs at least 3 bodies, got n_bodies = {self.n_bodies!r}")
        if not 0 <= self.local_change_scale <= 1:
            raise ConfigError(f"local_change_scale must be in [0, 1] (local changes lie in [-1, 1]), got "
                              f"{self.local_change_scale!r}")
        ages = tuple(float(a) for a in self.ages)
        if len(ages) != 2 or not 0 <= ages[0] < ages[1] <= 90:
            raise ConfigError(f"ages must be (youngest, oldest) years within [0, 90], got {self.ages!r}")
        object.__setattr__(self, "ages", ages)
        object.__setattr__(self, "n_bodies", int(self.n_bodies))  # plain numbers: the spec is hashed as JSON
        object.__setattr__(self, "local_change_scale", float(self.local_change_scale))
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def label(self) -> str:
        """A short name for tables: what the bodies are."""
        what = "phenotypes + local changes" if self.local_change_scale > 0 else "phenotypes only"
        ages = "" if self.ages == ANNY_AGES else f", ages {self.ages[0]:g}-{self.ages[1]:g}"
        return f"Anny generic, {what}{ages} ({self.n_bodies} bodies)"


def default_cache_dir() -> Path:
    """Where generic spaces are cached: DATA_ROOT/cache/generic_spaces."""
    from bliss_core.config import data_root

    return data_root() / "cache" / "generic_spaces"


def template_bodies(bodies, template: Template, shapes, batch_size: int = 64) -> np.ndarray:
    """(N, V, 3) float32 canonical bodies of `shapes` (`anny_body.BodyShapes`) in template topology: the canonical
    T-pose of `bodies` (`anny_body.AnnyBodies`) mapped by `template.from_anny`, as `synth` makes its truths."""
    out = np.empty((len(shapes), template.n_verts, 3), dtype=np.float32)
    for start in range(0, len(shapes), batch_size):
        verts = bodies.canonical(shapes.subset(np.arange(start, min(start + batch_size, len(shapes)))))["verts"]
        for i, v in enumerate(verts):  # (13718, 3) Anny vertices -> (V, 3)
            out[start + i] = template.from_anny @ v
    return out


def sample_generic_bodies(bodies, template: Template, spec: GenericSpaceSpec) -> np.ndarray:
    """(N, V, 3) float32: the random bodies of `spec` in template topology, canonical pose, metres."""
    shapes = bodies.sample_shapes(spec.n_bodies, spec.seed, spec.local_change_scale, ages=spec.ages)
    return template_bodies(bodies, template, shapes)


def space_key(template: Template, spec: GenericSpaceSpec, k: int, anny_version: str) -> str:
    """16 hex digits naming the generic space of `spec` with k components for this template and anny."""
    from bliss_core.models import template_content_digest

    a = template.from_anny.tocsr()
    h = hashlib.sha256(json.dumps(dict(format=FORMAT, spec=asdict(spec), k=int(k), anny=anny_version,
                                       template=template_content_digest(template))).encode())
    for arr in (a.data.astype("<f8"), a.indices.astype("<i8"), a.indptr.astype("<i8")):
        h.update(arr.tobytes())
    return h.hexdigest()[:16]


def generic_spaces(template: Template, spec: GenericSpaceSpec, ks: Sequence[int], cache_dir: Path, *,
                   bodies=None, log: Callable[[str], None] = lambda _: None) -> dict[int, ShapeSpace]:
    """The generic shape space of `spec` with each number of components in `ks`, from the cache in `cache_dir`
    or built (the bodies sampled once for all missing k) and cached.

    bodies: an `anny_body.AnnyBodies` to reuse (loaded here only when a space has to be built).
    Raises ConfigError for a k the bodies cannot support (k > N - 1).
    """
    bad = [k for k in ks if not 1 <= int(k) <= spec.n_bodies - 1]
    if bad:
        raise ConfigError(f"generic spaces of {spec.n_bodies} bodies support 1 to {spec.n_bodies - 1} components, "
                          f"asked for {bad}")
    from bliss_core.template_build import installed_anny_version

    cache_dir = Path(cache_dir)
    anny_version = installed_anny_version()
    paths = {int(k): cache_dir / f"generic-{space_key(template, spec, k, anny_version)}.npz" for k in ks}
    missing = [k for k, p in paths.items() if not p.is_file()]
    if missing:
        if bodies is None:
            from bliss_core.anny_body import AnnyBodies, default_cache_dirs
            from bliss_core.config import data_root
            from bliss_core.template_profile import profile_of

            default_cache_dirs(data_root() / "cache")  # unless the caller chose anny's and warp's caches
            bodies = AnnyBodies(profile_of(template.name).subject)  # the template's Anny model: a body or a head
        t0 = time.perf_counter()
        verts = sample_generic_bodies(bodies, template, spec)
        log(f"{spec.label}: sampled in {time.perf_counter() - t0:.0f} s")
        cache_dir.mkdir(parents=True, exist_ok=True)
        for k in missing:
            t0 = time.perf_counter()
            save_shape_space(fit_shape_space(verts, k=k), paths[k])
            log(f"{spec.label}: PCA k = {k} in {time.perf_counter() - t0:.0f} s -> {paths[k]}")
    return {k: load_shape_space(p) for k, p in paths.items()}


# ----------------------------------------------------------------------------------------------------
# Fitting spaces to scans


def pca_only_model(template: Template, space: ShapeSpace, config: BlissConfig, offset_solver=None):
    """The registration model of a round without a deformer, on `space`: g, then the final fit
    (`models.RoundModel`; `offset_solver` reuses a factorization made for the same template and final fit)."""
    from bliss_core.deformers import NoDeformer
    from bliss_core.final_fit import OffsetSolver
    from bliss_core.fit import FitModel
    from bliss_core.models import RoundModel, model_version

    cfg = config.replace(deformer="none")
    if cfg.final_fit.enabled and offset_solver is None:
        offset_solver = OffsetSolver(template.faces, template.n_verts, cfg.final_fit)
    solver = offset_solver if cfg.final_fit.enabled else None
    return RoundModel(template, FitModel(template, space, cfg.fit), NoDeformer(), solver, cfg,
                      model_version(space.version, None, cfg.digest()))


_KEY = ("space_version", "config_digest", "template", "scan_sha256")


def fit_spaces_to_scans(template: Template, spaces: Mapping[str, ShapeSpace], config: BlissConfig, ws,
                        scan_ids: Sequence[str], results_path: Path, *,
                        log: Callable[[str], None] = lambda _: None) -> pd.DataFrame:
    """Each space (by its label) fitted to each scan of workspace `ws` with g + the final fit (`pca_only_model`),
    against the scan's synthetic truth. Returns one row per (space, scan): the label, the space's version, K
    and N, the scan, the figures of `register.evaluate_registration` (cm; the "_pca" ones are g's X0, the
    others the final registration), `floor_v2v_centred_cm` (the truth projected on the space: what no fit in it
    can beat) and seconds.

    Rows are kept in `results_path` (Parquet), keyed by space version, settings digest, template and scan digest;
    those already there are reused, the others computed and the file rewritten after each scan."""
    from bliss_core import tables
    from bliss_core.chamfer import kdtree_threads
    from bliss_core.final_fit import OffsetSolver
    from bliss_core.metrics import v2v_centred_cm
    from bliss_core.models import template_content_digest
    from bliss_core.register import evaluate_registration, register_points
    from bliss_core.synth import load_truth
    from bliss_core.workspace import load_scan

    cfg = config.replace(deformer="none")
    digest, template_digest = cfg.digest(), template_content_digest(template)
    scans = tables.read_table(ws.table_path("scans"), tables.SCANS).set_index("scan_id")
    unknown = sorted(set(scan_ids) - set(scans.index))
    if unknown:
        raise ConfigError(f"scans {unknown[:5]} are not in {ws.root}'s scans table")
    results_path = Path(results_path)
    stored = {}  # key -> row, everything in the file (other spaces and settings included)
    if results_path.is_file():
        stored = {tuple(r[c] for c in _KEY): r for r in pd.read_parquet(results_path).to_dict("records")}
    solver = OffsetSolver(template.faces, template.n_verts, cfg.final_fit) if cfg.final_fit.enabled else None
    models = {label: pca_only_model(template, space, cfg, solver) for label, space in spaces.items()}
    out = []
    for scan_id in scan_ids:
        sha = scans.loc[scan_id, "sha256"]
        keys = {label: (space.version, digest, template_digest, sha) for label, space in spaces.items()}
        todo = [label for label, key in keys.items() if key not in stored]
        if todo:
            scan, truth = load_scan(ws, scan_id), load_truth(ws.truth_dir / f"{scan_id}.npz")
            canonical = truth["canonical_verts"].astype(np.float64)
            for label in todo:
                space = spaces[label]
                t0 = time.perf_counter()
                with kdtree_threads(1):
                    reg = register_points(models[label], scan.points)
                seconds = time.perf_counter() - t0
                floor = reconstruct(space, project(space, canonical))
                row = dict(zip(_KEY, keys[label]), space=label, n_components=space.n_components,
                           n_train=space.n_train, scan_id=scan_id, **evaluate_registration(template, reg, scan, truth),
                           floor_v2v_centred_cm=v2v_centred_cm(floor, canonical), seconds=seconds)
                stored[keys[label]] = row
                log(f"{label} on {scan_id}: v2v (centred) {row['v2v_centred_cm']:.2f} cm in {seconds:.1f} s")
            results_path.parent.mkdir(parents=True, exist_ok=True)
            with tables.atomic_open(results_path) as f:  # after each scan: an interrupted run keeps what is done
                pd.DataFrame(list(stored.values())).to_parquet(f, index=False)
        out += [dict(stored[key], space=label) for label, key in keys.items()]  # a stored row may have another label
    return pd.DataFrame(out)


def summarize_fits(rows: pd.DataFrame, order: Sequence[str] | None = None) -> list[dict]:
    """One record per space of `fit_spaces_to_scans` rows (in `order`, else as they come): means over the scans
    (cm) of the final registration's centred v2v (the headline), its median, raw v2v, v2p and posed v2v, g's X0
    centred v2v, the floor, and the median seconds per scan."""
    out = []
    for label in order or list(dict.fromkeys(rows["space"])):
        r = rows[rows["space"] == label]
        if r.empty:
            continue
        out.append(dict(space=label, n_train=int(r["n_train"].iloc[0]), k=int(r["n_components"].iloc[0]),
                        n_scans=len(r), v2v_cm=float(r["v2v_centred_cm"].mean()),
                        v2v_median_cm=float(r["v2v_centred_cm"].median()), v2v_raw_cm=float(r["v2v_cm"].mean()),
                        v2p_cm=float(r["v2p_cm"].mean()), posed_v2v_cm=float(r["posed_v2v_cm"].mean()),
                        v2v_g_cm=float(r["v2v_centred_pca_cm"].mean()),
                        floor_v2v_cm=float(r["floor_v2v_centred_cm"].mean()), seconds=float(r["seconds"].median())))
    return out
