"""CalibrationResult: what every calibration method returns (extrinsics and how it got there)."""

from __future__ import annotations

from dataclasses import dataclass, field

from kinfuse.io.extrinsics import Extrinsics, write_extrinsics


@dataclass
class CalibrationResult:
    """What calibrate() found: the extrinsics (with per-sensor diagnostics) and how it got there."""

    extrinsics: Extrinsics
    reference: str
    method: str
    pairs: list[dict] = field(default_factory=list)
    loop_closure: list[dict] = field(default_factory=list)
    floor: dict | None = None
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    output: str | None = None
    report: str | None = None
    # every edge after the joint solve: rot_deg, trans_mm, chi2 (r' Omega r); see graph.py
    edges: list[dict] = field(default_factory=list)
    # for the report picture: per sensor, cropped clouds in the sensor frame and the skeleton
    # start poses; the final poses are in `extrinsics`.
    clouds: dict = field(default_factory=dict, repr=False)
    start_poses: dict = field(default_factory=dict, repr=False)
    skeletons: dict = field(default_factory=dict, repr=False)

    @property
    def sensors(self) -> list[str]:
        return self.extrinsics.sensors

    def write(self, path) -> None:
        write_extrinsics(path, self.extrinsics)
        self.output = str(path)
