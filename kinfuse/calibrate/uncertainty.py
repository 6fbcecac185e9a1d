"""How sure a calibration is, from what the data show: each pair's model uncertainty checked
against the agreement of its fits on independent halves of the time, and the skeleton and the
depth refinement checked against each other.

Meaning (docs/extrinsics.md): a sensor's `sigma_trans_mm` / `sigma_rot_deg` are the expected size
of its pose error relative to the reference sensor, the root-mean-square of the norm of the
position error and of the rotation angle error; the stated bound is 2 sigma + 2 mm (2 sigma +
0.05 deg).
"""

from __future__ import annotations

import numpy as np

from kinfuse.geometry import move_information, skew, transform_error

BOUND_K, BOUND_MM, BOUND_DEG = 2.0, 2.0, 0.05


def bound(sigma: float, floor: float) -> float:
    """The stated bound of an error whose RMS is `sigma`."""
    return BOUND_K * sigma + floor


def _origin_sigmas(info_c: np.ndarray, pivot: np.ndarray, t_mm: np.ndarray) -> tuple[float, float]:
    """(rotation rad, source origin position mm) RMS of a fit's error, from its information
    about `pivot`."""
    cov = np.linalg.pinv(info_c)
    J = np.hstack([-skew(np.asarray(t_mm, float) - pivot), np.eye(3)])
    return (float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))),
            float(np.sqrt(max(np.trace(J @ cov @ J.T), 0.0))))


def held_out_inflation(est) -> tuple[float, float]:
    """Scale down a skeleton pair's information where its halves of the time disagree more
    than it says (in place); returns the variance factors (rotation, translation), >= 1.

    The fits on the two halves are independent only as far as the tracker's per-body offset
    changes between them; the model (skeleton._bias_mean_cov) credits no averaging over time,
    so each half is taken to be as uncertain as the whole: E|a - b|^2 = 2 sigma^2. A model that
    says less than the halves show was too confident, by that ratio (as a Birge ratio)."""
    rot_d, trans_d = est.info.get("halves_rot_deg"), est.info.get("halves_trans_mm")
    if rot_d is None or trans_d is None:
        return 1.0, 1.0
    if est.information is None:  # isotropic sigmas (skeleton-average): scale them
        f_r = max(1.0, (rot_d**2 / 2) / max(est.rot_sigma_deg, 1e-9) ** 2)
        f_t = max(1.0, (trans_d**2 / 2) / max(est.trans_sigma_mm, 1e-9) ** 2)
        est.rot_sigma_deg *= np.sqrt(f_r)
        est.trans_sigma_mm *= np.sqrt(f_t)
        return f_r, f_t
    pivot = np.asarray(est.info.get("pivot_mm", np.zeros(3)), float)
    M = np.eye(6)
    M[3:, :3] = skew(pivot)
    info_c = M.T @ np.asarray(est.information, float) @ M  # about the pivot
    t = est.T[:3, 3]
    rot, _ = _origin_sigmas(info_c, pivot, t)
    f_r = max(1.0, (np.radians(rot_d) ** 2 / 2) / max(rot, 1e-12) ** 2)
    info_c[:3, :3] /= f_r
    info_c[:3, 3:] /= np.sqrt(f_r)
    info_c[3:, :3] /= np.sqrt(f_r)
    _, pos = _origin_sigmas(info_c, pivot, t)
    # the origin's error is the pivot's plus the rotation's lever: only the first is scaled
    pivot_var = float(np.trace(np.linalg.pinv(info_c)[3:, 3:]))
    f_t = max(1.0, (trans_d**2 / 2 - (pos**2 - pivot_var)) / max(pivot_var, 1e-12))
    info_c[3:, 3:] /= f_t
    info_c[:3, 3:] /= np.sqrt(f_t)
    info_c[3:, :3] /= np.sqrt(f_t)
    est.information = move_information(info_c, pivot)
    return f_r, f_t


def methods_apart(first, final, method: str) -> tuple[dict[str, dict], list[str]]:
    """The skeletons' pose graph solution against the depth refinement's, per sensor: how far
    apart (diagnostics fields), the refinement's sigmas raised to what that distance shows
    (in place in `final.sigmas`), and a one-line warning where it is beyond what both state.

    The skeletons and the depth are independent measurements: if the skeleton's error has RMS
    s1 and the refinement's s2, their distance d has E d^2 = s1^2 + s2^2, so s2^2 >= d^2 - s1^2
    (one sample of it) is what the data show of the refinement, whatever its own figures say.
    The warning allows the distance of independent errors, 2 sqrt(s1^2 + s2^2) + the floor."""
    apart, notes = {}, []
    for s, sig in final.sigmas.items():
        sk = first.sigmas.get(s)
        if sk is None:
            continue
        rot, trans = transform_error(final.sensor_to_ref[s], first.sensor_to_ref[s])
        lim_mm = bound(float(np.hypot(sk["trans_mm"], sig["trans_mm"])), BOUND_MM)
        lim_deg = bound(float(np.hypot(sk["rot_deg"], sig["rot_deg"])), BOUND_DEG)
        apart[s] = {"skeleton_apart_deg": round(rot, 3), "skeleton_apart_mm": round(trans, 1)}
        if trans > lim_mm or rot > lim_deg:
            notes.append(f"sensor {s}: {method} and skeleton disagree by {rot:.2f} deg / "
                         f"{trans:.0f} mm, beyond their stated uncertainties (allowed "
                         f"{lim_deg:.2f} deg / {lim_mm:.0f} mm): check the result before use")
        sig["rot_deg"] = float(max(sig["rot_deg"], np.sqrt(max(rot**2 - sk["rot_deg"] ** 2, 0))))
        sig["trans_mm"] = float(max(sig["trans_mm"],
                                    np.sqrt(max(trans**2 - sk["trans_mm"] ** 2, 0))))
    return apart, notes
