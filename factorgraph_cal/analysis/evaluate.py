"""How good is a calibration: the raster → VF mapping, against truth and as predicted.

The principal point and the tilt of a camera are nearly interchangeable
(method.md §5), and the reference camera's principal point defines VF itself;
so calibrations are judged on the *mapping* ``(x, y) ↦ e_vf = R_vf_cam ·
dir(x, y; p)`` over a grid of the sensor, after one rotation common to all
cameras (the VF ambiguity) is removed:

* actual:     ``Q = argmin Σ |Q e_est − e_true|²`` (Wahba over all cameras' grid
  points), then the RMS angle of ``Q e_est`` from ``e_true`` per camera;
* predicted:  the linearized error ``δe = D δθ`` (D: ∂ grid directions / ∂ all
  cameras' parameters, numerically), its common-rotation part projected out
  (``Π = I − E E⁺``, ``E`` the stacked ``−[e×]``), then
  ``sqrt(tr(Π D P Dᵀ Πᵀ)_camera / n_points)`` with P the joint covariance.
"""

from __future__ import annotations

import numpy as np

from factorgraph_cal.geometry import camera as cm
from factorgraph_cal.geometry import rotations
from factorgraph_cal.constants import ARCSEC_RAD



def sensor_grid(width_px: int, height_px: int, n: int = 11):
    x, y = np.meshgrid(np.linspace(-0.5, width_px - 0.5, n), np.linspace(-0.5, height_px - 0.5, n))
    return x.ravel(), y.ravel()


def mapping_directions(R_vf_cam, p, pixel_size_mm, width_px, height_px, n=11) -> np.ndarray:
    """VF unit vectors of a grid of raster points: ``R_vf_cam · dir(x, y; p)``."""
    x, y = sensor_grid(width_px, height_px, n)
    return cm.raster_to_direction(x, y, cm.Intrinsics.from_vector(p, pixel_size_mm)) @ np.asarray(R_vf_cam).T


def _angle(a, b):
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def mapping_error_arcsec(estimated: list[dict], truth: list[dict], n=11) -> dict:
    """Per camera RMS angle (″) between estimated and true mappings after one common rotation.

    Each item: ``{"id", "R_vf_cam", "p", "pixel_size_mm", "width_px", "height_px"}``.
    """
    est = [mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"], c["height_px"], n)
           for c in estimated]
    tru = [mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"], c["height_px"], n)
           for c in truth]
    Q = rotations.solve_wahba(np.concatenate(est), np.concatenate(tru))
    return {c["id"]: float(np.sqrt(np.mean(_angle(e @ Q.T, t) ** 2)) / ARCSEC_RAD)
            for c, e, t in zip(estimated, est, tru)}


def _param_vector_effect(c: dict, name: str, h: float, n: int, u: float = 0.0) -> np.ndarray:
    """Central difference of the camera's grid directions w.r.t. one parameter.  A rig term (rig.py) acts
    through the covariate ``u`` (K or h from the reference): ``F_ppm_per_*`` as ``F · 1e-6 u`` of F,
    ``rot_*_per_*`` as ``u`` of the rotation (u² for the quadratic ``…2`` terms), ``time_offset_s`` not at all (it moves the sky, not the
    mapping)."""
    if name == "time_offset_s":
        return np.zeros(3 * n * n)
    if "_per_" in name:
        base = "F_mm" if name.startswith("F_ppm") else name.split("_per_")[0]
        uu = u * u if name.endswith("2") else u  # the quadratic terms (…_per_hour2) act through u²
        factor = float(c["p"][0]) * 1e-6 * uu if base == "F_mm" else uu
        return factor * _param_vector_effect(c, base, _STEP[base], n) if factor else np.zeros(3 * n * n)
    R, p = np.asarray(c["R_vf_cam"]), np.asarray(c["p"], dtype=float)

    def dirs(sign):
        Rs, ps = R, p.copy()
        if name.startswith("rot_"):
            d = np.zeros(3)
            d["xyz".index(name[-1])] = sign * h
            Rs = R @ rotations.exp_so3(d)
        else:
            ps[cm.INTRINSICS_NAMES.index(name)] += sign * h
        return mapping_directions(Rs, ps, c["pixel_size_mm"], c["width_px"], c["height_px"], n)

    return ((dirs(+1) - dirs(-1)) / (2 * h)).ravel()


_STEP = {"rot_x": 1e-6, "rot_y": 1e-6, "rot_z": 1e-6, "F_mm": 1e-4, "x0_px": 1e-3, "y0_px": 1e-3, "k1": 1e-5,
         "k2": 1e-4}


def predicted_mapping_sigma_arcsec(estimated: list[dict], parameters: list[str], covariance: np.ndarray,
                                   n=11, u: dict | None = None) -> dict:
    """Per camera predicted RMS mapping error (″) from the joint covariance of ``parameters``
    (names ``"<camera>.<param>"`` as in results.json), common rotation removed; with a changing rig the
    mapping at covariate ``u`` (camera id → K or h from the reference; default 0: at the reference,
    where the rig terms do not enter) and ``estimated`` the cameras' values there."""
    ids = [c["id"] for c in estimated]
    by_id = {c["id"]: c for c in estimated}
    dirs = [mapping_directions(c["R_vf_cam"], c["p"], c["pixel_size_mm"], c["width_px"], c["height_px"], n)
            for c in estimated]
    sizes = [d.size for d in dirs]
    offsets = np.cumsum([0] + sizes)
    D = np.zeros((offsets[-1], len(parameters)))
    for j, full in enumerate(parameters):
        cid, name = full.split(".", 1)
        k = ids.index(cid)
        D[offsets[k]:offsets[k + 1], j] = _param_vector_effect(by_id[cid], name, _STEP.get(name, 0.0), n,
                                                               (u or {}).get(cid, 0.0))
    E = -rotations.skew(np.concatenate(dirs)).reshape(-1, 3)  # δe = ω × e = −[e×] ω
    Pi = np.eye(len(E)) - E @ np.linalg.pinv(E)
    S = Pi @ D @ covariance @ D.T @ Pi.T
    out = {}
    for k, cid in enumerate(ids):
        blk = np.diag(S)[offsets[k]:offsets[k + 1]]
        out[cid] = float(np.sqrt(np.sum(blk) / (sizes[k] / 3)) / ARCSEC_RAD)
    return out
