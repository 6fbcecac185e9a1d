"""PairEstimate: one method's estimate of one sensor pair's transform, for the pose graph."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PairEstimate:
    """dst <- src rigid transform from one method, with what it was based on."""

    src: str
    dst: str
    T: np.ndarray  # 4x4, mm: p_dst = T @ p_src
    method: str
    frames_used: int = 0
    points_used: int = 0
    residual_rms_mm: float = float("nan")
    rot_sigma_deg: float = float("nan")  # rough 1-sigma uncertainty, for pose-graph weights
    trans_sigma_mm: float = float("nan")
    info: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    # 6x6 information of T (graph.INFORMATION_CONVENTION: left perturbation in the dst frame);
    # None: the pose graph builds an isotropic one from the two sigmas
    information: np.ndarray | None = None
    # what the stated uncertainty uses instead of `information` (None: the same): the part of
    # the measurement that vouches for its accuracy (planes: the faces without the people)
    stated_information: np.ndarray | None = None
