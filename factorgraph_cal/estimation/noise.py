"""Star noise by brightness (method.md §5): the centroid noise of a star grows as it fades, and the
image motion of the atmosphere sets a floor, so one σ for all stars is set by the faint ones.

Each camera's stars are split into 1-mag classes of brightness, and each class has its own variance
component (a floor — the image motion of each star — plus the centroid's photon and background noise,
which grow as the star fades): its residual variance measured in the outer loop over its full-weight
stars, with its share of the stars' redundancy ``r_k = r_stars · n_k / n`` (the leverage of the M
parameters, M ≪ 2n, split by count); a star's variance is interpolated linearly in log brightness
between the classes' centres.

Brightness is the detection's flux where the camera's detections all have one, else the catalog
magnitude's ``10^(−0.4 Hp)`` (``kind`` says which); brighter is larger either way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAG_STEP = 1.0  # brightness classes 1 mag wide (a factor 10^0.4 in brightness)
MIN_STARS_PER_CLASS = 30  # fewer make a class's variance too uncertain: merged with its fainter neighbour
MODELS = ("brightness", "single")


def brightness_from_magnitude(mag) -> np.ndarray:
    """``10^(−0.4 mag)``: a flux-like brightness from a catalog magnitude."""
    return 10.0 ** (-0.4 * np.asarray(mag, dtype=float))


def class_edges(brightness: np.ndarray) -> np.ndarray:
    """Class edges (ascending; the outer ones −inf, +inf): 1-mag steps up from the faintest star, a class
    with fewer than MIN_STARS_PER_CLASS stars merged into the next fainter one."""
    b = np.sort(np.asarray(brightness, dtype=float))
    if len(b) < 2 * MIN_STARS_PER_CLASS or b[0] <= 0:
        return np.array([-np.inf, np.inf])
    inner = list(b[0] * 10 ** (0.4 * MAG_STEP * np.arange(1, int(np.log10(b[-1] / b[0]) / (0.4 * MAG_STEP)) + 1)))
    while inner:  # merge from the bright end: the brightest classes are the sparse ones
        if np.sum(b >= inner[-1]) >= MIN_STARS_PER_CLASS:
            break
        inner.pop()
    edges = [-np.inf]
    for e in inner:  # and any thin class in between into its fainter neighbour
        if np.sum((b >= edges[-1]) & (b < e)) >= MIN_STARS_PER_CLASS:
            edges.append(e)
    return np.array(edges + [np.inf])


def class_of(brightness, edges) -> np.ndarray:
    """The class index of each brightness (class k: edges[k] ≤ b < edges[k + 1])."""
    return np.clip(np.searchsorted(np.asarray(edges, dtype=float), np.asarray(brightness, dtype=float),
                                   side="right") - 1, 0, len(edges) - 2)


def class_centres(brightness: np.ndarray, cls: np.ndarray, n_classes: int) -> np.ndarray:
    """Each class's centre: the geometric mean brightness of its stars (NaN for an empty class)."""
    logb = np.log(np.maximum(np.asarray(brightness, dtype=float), 1e-300))
    n = np.bincount(cls, minlength=n_classes)
    return np.exp(np.bincount(cls, weights=logb, minlength=n_classes) / np.maximum(n, 1)) * np.where(n > 0, 1, np.nan)


@dataclass(frozen=True)
class NoiseModel:
    """One camera's star noise (px, ideal plane, per axis) by brightness: the variance measured in each
    1-mag class of brightness, interpolated linearly in log brightness between the classes' centres
    (flat beyond the outer ones)."""

    kind: str  # "flux" or "catalog" (10^(−0.4 Hp))
    edges: tuple  # class edges of the brightness; the outer ones ∓inf
    centres: tuple  # per class: the geometric mean brightness of its stars
    sigma_px: tuple  # per class: the residuals' sigma, corrected for the parameters' share
    n_stars: tuple  # per class: the full-weight stars it was measured on

    def sigma_of(self, brightness) -> np.ndarray:
        """Each star's noise sigma (px) from its brightness."""
        c = np.log(np.asarray(self.centres, dtype=float))
        v = np.asarray(self.sigma_px, dtype=float) ** 2
        ok = np.isfinite(c) & np.isfinite(v)
        if not ok.any():
            return np.full(np.shape(brightness), np.nan)
        x = np.log(np.maximum(np.asarray(brightness, dtype=float), 1e-300))
        return np.sqrt(np.interp(x, c[ok], v[ok]))

    def to_dict(self) -> dict:
        """As results.json writes it (the outer edges as null: JSON has no infinities)."""
        fin = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
        return {"brightness": self.kind, "edges": [fin(e) for e in self.edges],
                "centres": [fin(c) for c in self.centres], "sigma_px": [fin(s) for s in self.sigma_px],
                "n_stars": [int(n) for n in self.n_stars]}

    @classmethod
    def from_dict(cls, d: dict) -> "NoiseModel":
        e = [float(x) if x is not None else (-np.inf if k == 0 else np.inf) for k, x in enumerate(d["edges"])]
        nan = lambda x: float("nan") if x is None else float(x)  # noqa: E731
        return cls(str(d["brightness"]), tuple(e), tuple(nan(c) for c in d["centres"]),
                   tuple(nan(s) for s in d["sigma_px"]), tuple(int(n) for n in d["n_stars"]))


class BrightnessNoise:
    """The estimator's state of the noise model: per star (StarArrays order) its camera and class; per
    class its centre and measured variance.  ``update`` is one variance-component round."""

    def __init__(self, cam: np.ndarray, brightness: np.ndarray, base_sigma_px: np.ndarray, n_cameras: int):
        self.cam, self.n_cameras, self.brightness = cam, n_cameras, np.asarray(brightness, dtype=float)
        self.cls = np.zeros(len(cam), dtype=np.int64)
        self.edges, self.offset = [], [0]
        for i in range(n_cameras):
            m = cam == i
            e = class_edges(self.brightness[m])
            self.edges.append(e)
            self.cls[m] = self.offset[-1] + class_of(self.brightness[m], e)
            self.offset.append(self.offset[-1] + len(e) - 1)
        C = self.offset[-1]
        self.centres = class_centres(self.brightness, self.cls, C)
        # start from the session's centroid sigma (one level per camera)
        base = np.bincount(self.cls, weights=base_sigma_px, minlength=C) / np.maximum(np.bincount(self.cls, minlength=C), 1)
        self.sigma_class = base.copy()
        self.n = np.zeros(C, dtype=np.int64)

    def model(self, i: int, kind: str, variance_factor: float = 1.0) -> NoiseModel:
        """Camera i's NoiseModel, scaled by σ̂² (the covariance's scaling)."""
        k = slice(self.offset[i], self.offset[i + 1])
        root = float(np.sqrt(variance_factor))
        return NoiseModel(kind, tuple(float(x) for x in self.edges[i]), tuple(float(c) for c in self.centres[k]),
                          tuple(float(x) * root for x in self.sigma_class[k]), tuple(int(n) for n in self.n[k]))

    def sigma_px(self) -> np.ndarray:
        out = np.empty(len(self.cam))
        for i in range(self.n_cameras):
            m = self.cam == i
            out[m] = self.model(i, "").sigma_of(self.brightness[m])
        return out

    def update(self, e: np.ndarray, inlier: np.ndarray, redundancy_fraction: float) -> float:
        """Per class, the residuals' variance per axis ``v_k = Σ|e|² / (2 n_k ρ)`` over its full-weight
        stars (ρ = r_stars / 2R: the parameters' share of the residuals, split by count); a class without
        full-weight stars keeps its value. Returns the largest relative change of a class's σ."""
        e2 = np.sum(e ** 2, axis=1)
        C = self.offset[-1]
        ok = inlier & np.isfinite(e2)
        self.n = np.bincount(self.cls[ok], minlength=C)
        s = np.bincount(self.cls[ok], weights=e2[ok], minlength=C)
        new = np.where(self.n > 0, np.sqrt(s / np.maximum(2 * self.n * redundancy_fraction, 1e-300)),
                       self.sigma_class)
        change = float(np.max(np.abs(new / np.maximum(self.sigma_class, 1e-300) - 1))) if C else 0.0
        self.sigma_class = new
        return change


def noise_model(fit, i: int) -> NoiseModel:
    """Camera i's NoiseModel from a fit (estimator.Fit): the brightness model, or with one noise level
    for all stars one class (the centroid sigma × the noise scale), both scaled by σ̂²."""
    pb = fit.problem
    kind = pb.brightness_kind[i] if pb.brightness_kind else "catalog"
    if fit.brightness_noise is not None:
        return fit.brightness_noise.model(i, kind, fit.variance_factor)
    keys = [k for k in pb.blocks if k[1] == i]
    s = float(np.median(np.concatenate([fit.sigma_px[k] for k in keys]))) if keys else 0.0
    b = np.concatenate([pb.blocks[k].brightness for k in keys]) if keys else np.ones(1)
    n = int(np.sum([np.sum(fit.weights[k] >= 1.0) for k in keys]))
    return NoiseModel(kind, (-np.inf, np.inf), (float(np.exp(np.mean(np.log(np.maximum(b, 1e-300))))),),
                      (s * np.sqrt(fit.variance_factor),), (n,))
