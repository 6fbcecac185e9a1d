"""What a body tracker reports, given the truth: visibility, track life, errors, confidences.

Per sensor a `SensorTracker` keeps one track slot per simulated person. Each frame:
- visibility (`joint_visibility`): a joint is in view when it projects into a measured pixel,
  in range when its depth is within the camera's range, occluded when the ray from the sensor to
  it hits something clearly in front of it (the room, another person, or its own body when the
  hit is deeper than the joint sits inside its own mesh, e.g. the far arm behind the torso);
- track life: a person becomes a body (new body_id) after `acquire_frames` frames with at least
  `acquire_score` of their joints visible, and is lost after `lose_frames` frames below
  `lose_score`; a re-acquired person always gets a new id, as the SDK does;
- errors, in the sensor frame: white jitter growing towards the extremities and with distance
  (larger along the depth axis), a per-track body bias (Ornstein-Uhlenbeck, tens of mm) plus a
  smaller per-joint one, and extra drift on joints the tracker cannot see;
- confidence: MEDIUM when visible, LOW when occluded or out of view, NONE out of depth range
  (the SDK never reports HIGH);
- front/back confusion: while a person faces away from the sensor, stretches of frames come out
  mirrored (left/right labels swapped, the body taken to face the sensor).
`TrackingModel.realistic()` (the default of the exercise-rig scenes, any scene's with
`tracking="realistic"`) adds what real k4abt streams show and the basic model lacks; each
effect is a parameter, 0 switches it off:
- mirrored for the whole track: a body first seen from behind is often reported facing the
  camera, left/right swapped, for the whole life of its track (issue 10's independent scene);
  `flip_persist` of the flips last while the track lives, even when the person turns round,
  until they have faced the sensor squarely for `flip_release_s` (inf: never);
- occluded joints still MEDIUM (DESIGN.md: the SDK often says MEDIUM for joints it cannot see),
  held for stretches, with the drift of a hidden joint;
- id swaps: two people crossing in a sensor's view can come out of it with their ids exchanged;
- ghosts: short false bodies (a few frames) beside a real person, mostly LOW, with new ids;
- tracker restarts: every id of a sensor changes at once (and the left/right guess is redone);
- joint orientations: a per-track, per-joint bias on top of the jitter, and joint frames turned
  180 degrees about their bone for stretches (real streams: per-joint rotations scatter ~12
  degrees median between two sensors and 11.5 % are over 30 degrees off).
`TrackingModel.preset(name)` for name in REAL_NOISE adds to the basic model the noise real
two-Kinect recordings show (issue 20: there the fused wrists jittered more, and the fused limbs
varied more, than the steadier sensor's): errors growing faster than linearly with depth and
where the body is seen edge-on (`hetero`), a temporally correlated error with little white
jitter (`correlated`), constant per-joint biases per track (`biased`), one sensor much noisier
than the other (`noisy1`), a body side-on to one sensor (`grazing`, with the grazing scene), and
all at once (`reallike`).
All random draws have the same shapes every frame, so a stream depends only on the seed; the
realistic effects draw from their own generator (`rng_extra`), so switching them on leaves the
basic model's draws as they were.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinfuse.geometry import matrix_to_quat
from kinfuse.skeleton import K4ABT32, BodyFrame, Confidence

J = K4ABT32.n_joints

# How far from the trunk each joint is, for jitter and bias scaling (1 = pelvis).
_EXTREMITY = {
    "PELVIS": 1.0, "SPINE_NAVEL": 1.0, "SPINE_CHEST": 1.0, "NECK": 1.2, "CLAVICLE": 1.2,
    "HIP": 1.2, "SHOULDER": 1.4, "HEAD": 1.4, "ELBOW": 1.8, "KNEE": 1.8, "NOSE": 1.8,
    "EYE": 1.8, "EAR": 1.8, "WRIST": 2.4, "ANKLE": 2.4, "HAND": 3.0, "FOOT": 3.0,
    "HANDTIP": 4.0, "THUMB": 4.0,
}  # fmt: skip
EXTREMITY = np.array([_EXTREMITY[n.removesuffix("_LEFT").removesuffix("_RIGHT")]
                      for n in K4ABT32.joint_names])


@dataclass(frozen=True)
class TrackingModel:
    """Parameters of the simulated body tracker (mm, seconds, degrees)."""

    jitter_mm: float = 4.0  # per axis, pelvis at 2 m; x EXTREMITY, x (0.5 + 0.25 * depth_m)
    depth_axis_factor: float = 1.5  # jitter along the camera z axis is larger
    body_bias_mm: float = 20.0  # per axis, stationary sigma of the per-track offset
    body_bias_tau_s: float = 4.0
    joint_bias_mm: float = 5.0  # per axis, x EXTREMITY
    joint_bias_tau_s: float = 1.5
    hidden_mm: float = 30.0  # per axis, extra drift (+ half as much jitter) of unseen joints
    hidden_tau_s: float = 1.0
    orientation_deg: float = 3.0  # x EXTREMITY
    min_depth_mm: float = 500.0
    max_depth_mm: float = 3860.0
    self_margin_mm: float = 60.0  # own-body hits this much deeper than the joint's depth in it
    other_margin_mm: float = 40.0  # anything else this much in front of the joint occludes it
    acquire_score: float = 0.6
    acquire_frames: int = 5
    lose_score: float = 0.3
    lose_frames: int = 8
    facing_away_deg: float = 110.0
    flip_onset_s: float = 4.0  # mean wait before a mirrored stretch while facing away
    flip_mean_s: float = 1.5
    flip_min_s: float = 0.5
    flip_at_acquire: float = 0.3  # chance a body first seen from behind starts mirrored
    # -- realistic effects (see the module docstring); 0 switches each off -----------------------
    flip_persist: float = 0.0  # chance a mirrored stretch lasts as long as the track ...
    flip_release_s: float = float("inf")  # ... or until the person faced the sensor this long
    occluded_medium: float = 0.0  # fraction of occluded joints still reported MEDIUM
    occluded_medium_s: float = 0.7  # how long such a MEDIUM/LOW decision holds (mean)
    swap_chance: float = 0.0  # chance two people crossing (pelvises closer than swap_mm) swap ids
    swap_mm: float = 450.0
    ghosts_per_min: float = 0.0  # short false bodies per sensor per minute
    ghost_frames: tuple[int, int] = (2, 8)
    restarts_per_min: float = 0.0  # the sensor's tracker restarts: every id changes at once
    orientation_bias_deg: float = 0.0  # per track and joint, x sqrt(EXTREMITY), OU
    orientation_bias_tau_s: float = 3.0
    twist_fraction: float = 0.0  # share of time a joint frame is turned 180 deg about its bone
    twist_mean_s: float = 0.8
    # -- real-like noise (issue 20: two real Kinects on one person; module docstring). These
    # draw from a third generator (`rng_noise`), so switching them on changes no other draw.
    depth_power: float = 0.0  # errors x (depth / 2 m) ** depth_power: grow faster than linearly
    grazing_gain: float = 0.0  # errors x (1 + grazing_gain * (1 - |facing cos|)): seen edge-on
    correlated_mm: float = 0.0  # per axis, x EXTREMITY: a wandering (OU) error, smoothed ...
    correlated_tau_s: float = 0.3  # ... once more (the tracker's filter), time constant
    fixed_bias_mm: float = 0.0  # per axis, x EXTREMITY: per track and joint, constant
    noisy_sensor: int = -1  # this sensor's (index) jitter, correlated error and biases ...
    noisy_factor: float = 1.0  # ... are this many times the others'

    @classmethod
    def realistic(cls, **overrides) -> TrackingModel:
        """The basic model plus what real k4abt streams show (module docstring); the values
        are set so the effects are as frequent as the issues report, e.g. per-sensor joint
        orientation errors with a ~8.5 degree median (12 between two sensors) and ~6 % of joint
        frames over 30 degrees off (11.5 % between two sensors)."""
        base = dict(flip_onset_s=8.0, flip_at_acquire=0.6, flip_persist=0.6,
                    flip_release_s=2.0, occluded_medium=0.6, swap_chance=0.3,
                    ghosts_per_min=3.0, restarts_per_min=0.5, orientation_deg=1.0,
                    orientation_bias_deg=3.5, twist_fraction=0.05)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def preset(cls, name: str) -> TrackingModel:
        if name == "basic":
            return cls()
        if name == "realistic":
            return cls.realistic()
        if name in REAL_NOISE:
            return cls(**REAL_NOISE[name])
        raise ValueError(f"unknown tracking model {name!r} (known: basic, realistic, "
                         f"{', '.join(REAL_NOISE)})")

    def jitter_sigma_mm(self, depth_mm) -> np.ndarray:
        """(..., J) per-axis white jitter of joints at depths (..., J) mm (the depth axis gets
        `depth_axis_factor` more)."""
        z = np.asarray(depth_mm, float) / 1000.0
        return self.jitter_mm * EXTREMITY * (0.5 + 0.25 * np.maximum(z, 0.0))

    def bound_mm(self, depth_mm, hidden) -> np.ndarray:
        """(..., J) a distance every reported joint stays within of the truth: 6 sigma of the
        combined errors on the worst (depth) axis, so a 3D miss is a < 1e-7 event. depth_mm and
        `hidden` are (..., J); hidden joints include their extra drift."""
        var = (self.body_bias_mm ** 2 + (self.joint_bias_mm * EXTREMITY) ** 2
               + (self.jitter_sigma_mm(depth_mm) * self.depth_axis_factor) ** 2)
        var = var + np.where(hidden, 1.25 * self.hidden_mm ** 2, 0.0)
        return 6.0 * np.sqrt(var)


# The real-like noise conditions of issue 20 (basic model plus one effect each, "reallike" all of
# them): what real two-Kinect recordings of one person show and the basic model (white jitter,
# slowly drifting biases) lacks. Sizes are set so a sensor's wrist jitter and limb-length std are
# of the real recordings' order (wrists 14-18 mm/frame^2, shins 9-16 mm std, issue 20).
REAL_NOISE: dict[str, dict] = {
    # ToF depth noise and the tracker's fit grow faster than linearly with distance and where
    # the body is seen edge-on (sparse, mixed returns at grazing incidence)
    "hetero": dict(depth_power=2.0, grazing_gain=2.0),
    # the tracker smooths over frames: errors wander over a few frames, the white part is small
    "correlated": dict(jitter_mm=1.5, correlated_mm=12.0, correlated_tau_s=0.3),
    # each sensor places some joints consistently off (bone lengths differ between sensors:
    # issue 10 saw one shin at 407 mm from one sensor and 389 mm from the other)
    "biased": dict(fixed_bias_mm=10.0),
    # one sensor much noisier than the other (farther, worse light, a worse unit)
    "noisy1": dict(noisy_sensor=1, noisy_factor=2.5),
    # a wrist seen at a grazing angle: the grazing scene turns the person side-on to sensor1,
    # whose far arm is then behind the body and its near one at the silhouette edge
    "grazing": dict(grazing_gain=3.0, occluded_medium=0.6),
    "reallike": dict(depth_power=2.0, grazing_gain=2.0, jitter_mm=2.0, correlated_mm=10.0,
                     correlated_tau_s=0.3, fixed_bias_mm=8.0, noisy_sensor=1,
                     noisy_factor=2.0, occluded_medium=0.6),
}


def joint_visibility(scene, origin_mm: np.ndarray, joints_world: np.ndarray,
                     own_depth_mm: np.ndarray, model: TrackingModel) -> np.ndarray:
    """(P, J) True where the line of sight from `origin_mm` to a joint is blocked.

    Person p is geometry p + 1 in `scene` (see scene.raycaster); `own_depth_mm` (P, J) is how
    deep each joint sits inside its own mesh.
    """
    import open3d as o3d

    P = len(joints_world)
    d = joints_world - origin_mm
    rays = np.concatenate([np.broadcast_to(origin_mm, d.shape), d], axis=2).reshape(-1, 6)
    hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    t = hit["t_hit"].numpy().reshape(P, J)
    gid = hit["geometry_ids"].numpy().reshape(P, J).astype(np.int64)
    gap = (1.0 - t) * np.linalg.norm(d, axis=2)  # how far in front of the joint the hit is
    own = gid == (np.arange(P) + 1)[:, None]
    margin = np.where(own, own_depth_mm + model.self_margin_mm, model.other_margin_mm)
    return np.isfinite(t) & (t < 1.0) & (gap > margin)


@dataclass
class Report:
    """One sensor's body frame and which person each reported body is."""

    frame: BodyFrame
    person_index: np.ndarray  # (N,) index into the simulated people
    flipped: np.ndarray  # (N,) bool, reported mirrored
    # The frame's bodies are the N of person_index first, then `ghosts` false ones.
    ghosts: int = 0


@dataclass
class SensorTracker:
    """Track slots of all P people for one sensor; `step` once per body frame."""

    n_people: int
    rng: np.random.Generator
    model: TrackingModel = field(default_factory=TrackingModel)
    dt_s: float = 1 / 30
    rng_extra: np.random.Generator | None = None  # the realistic effects' draws
    rng_noise: np.random.Generator | None = None  # the real-like noise's draws
    index: int = 0  # which sensor this is (TrackingModel.noisy_sensor)

    def __post_init__(self):
        P = self.n_people
        self.tracked = np.zeros(P, bool)
        self.body_id = np.zeros(P, np.int64)
        self.good = np.zeros(P, np.int64)
        self.bad = np.zeros(P, np.int64)
        self.flipped = np.zeros(P, bool)
        self.flip_left_s = np.zeros(P)
        self.bias_body = np.zeros((P, 3))
        self.bias_joint = np.zeros((P, J, 3))
        self.bias_hidden = np.zeros((P, J, 3))
        self.next_id = 1
        self.flip_sticky = np.zeros(P, bool)
        self.facing_s = np.zeros(P)  # how long each person has faced the sensor squarely
        self.says_medium = np.zeros((P, J), bool)
        self.close = np.zeros((P, P), bool)
        self.bias_rot = np.zeros((P, J, 3))
        self.twisted = np.zeros((P, J), bool)
        self.ghost_left = 0
        self.ghost_id = 0
        self.ghost_of = 0
        self.ghost_offset = np.zeros(3)
        self.ghost_medium = np.zeros(J, bool)
        self.bias_corr = np.zeros((P, J, 3))
        self.corr_raw = np.zeros((P, J, 3))
        self.bias_fixed = np.zeros((P, J, 3))
        if self.rng_extra is None:
            self.rng_extra = np.random.default_rng(0)
        if self.rng_noise is None:
            self.rng_noise = np.random.default_rng(1)

    def _ou(self, x: np.ndarray, sigma, tau_s: float, noise: np.ndarray) -> np.ndarray:
        a = np.exp(-self.dt_s / tau_s)
        return x * a + np.asarray(sigma) * np.sqrt(1 - a * a) * noise

    def step(self, timestamp_usec: int, frame_id: int, joints: np.ndarray, frames: np.ndarray,
             mirror_joints: np.ndarray, mirror_frames: np.ndarray, in_view: np.ndarray,
             occluded: np.ndarray, facing_cos: np.ndarray) -> Report:
        """joints (P, J, 3) and frames (P, J, 3, 3) in this sensor's frame, their mirrored
        versions (see body.mirrored), in_view/occluded (P, J), facing_cos (P,): cosine between
        where each person faces and the direction to the sensor."""
        m, rng, P = self.model, self.rng, self.n_people
        # Fixed-shape draws every frame (see the module docstring).
        n_body, n_joint, n_hidden = (rng.standard_normal((P, 3)), rng.standard_normal((P, J, 3)),
                                     rng.standard_normal((P, J, 3)))
        n_jitter, n_rot = rng.standard_normal((P, J, 3)), rng.standard_normal((P, J, 3))
        n_hidden_white = rng.standard_normal((P, J, 3))
        u_flip, u_dur = rng.random(P), rng.random(P)
        n_init = rng.standard_normal((P, 3)), rng.standard_normal((P, J, 3))
        x = self._extra_draws()
        n_corr, n_fixed = (self.rng_noise.standard_normal((P, J, 3)),
                           self.rng_noise.standard_normal((P, J, 3)))

        depth = joints[..., 2]
        in_range = (depth >= m.min_depth_mm) & (depth <= m.max_depth_mm)
        visible = in_view & in_range & ~occluded
        score = visible.mean(axis=1)

        # Track life, with hysteresis both ways.
        self.good = np.where(~self.tracked & (score >= m.acquire_score), self.good + 1, 0)
        self.bad = np.where(self.tracked & (score < m.lose_score), self.bad + 1, 0)
        lost = self.tracked & (self.bad >= m.lose_frames)
        new = ~self.tracked & (self.good >= m.acquire_frames)
        self.tracked = (self.tracked & ~lost) | new
        self.good[new] = 0
        self.flipped[lost] = False
        for i in np.flatnonzero(new):
            self.body_id[i] = self.next_id
            self.next_id += 1
        self.bias_body[new] = m.body_bias_mm * n_init[0][new]
        self.bias_joint[new] = (m.joint_bias_mm * EXTREMITY[:, None]) * n_init[1][new]
        self.bias_hidden[new] = 0.0
        new = self._restart(new, x)
        self._swap(joints, x)

        self.bias_body = self._ou(self.bias_body, m.body_bias_mm, m.body_bias_tau_s, n_body)
        self.bias_joint = self._ou(self.bias_joint, m.joint_bias_mm * EXTREMITY[:, None],
                                   m.joint_bias_tau_s, n_joint)
        self.bias_hidden = self._ou(self.bias_hidden, m.hidden_mm, m.hidden_tau_s, n_hidden)
        if m.correlated_mm > 0:  # a wandering error, smoothed once more (the tracker's filter)
            scale = m.correlated_mm * EXTREMITY[:, None]
            self.corr_raw[new] = scale * n_corr[new]
            self.bias_corr[new] = self.corr_raw[new]
            self.corr_raw = self._ou(self.corr_raw, scale, m.correlated_tau_s, n_corr)
            a = np.exp(-self.dt_s / m.correlated_tau_s)
            self.bias_corr = a * self.bias_corr + (1.0 - a) * self.corr_raw
        if m.fixed_bias_mm > 0:
            self.bias_fixed[new] = (m.fixed_bias_mm * EXTREMITY[:, None]) * n_fixed[new]

        self._flip(new, facing_cos, u_flip, u_dur, x["persist"], lost)
        self._orientation_state(new, x)

        idx = np.flatnonzero(self.tracked)
        flip = self.flipped[idx]
        if not len(idx):
            return Report(BodyFrame.empty(J, int(timestamp_usec), int(frame_id)), idx, flip)
        pos = np.where(flip[:, None, None], mirror_joints[idx], joints[idx])
        rot = np.where(flip[:, None, None, None], mirror_frames[idx], frames[idx])
        # Visibility follows the labels: a mirrored label shows its true counterpart.
        vis_lab = np.where(flip[:, None], visible[idx][:, K4ABT32.mirror], visible[idx])
        rng_lab = np.where(flip[:, None], in_range[idx][:, K4ABT32.mirror], in_range[idx])
        depth_lab = pos[..., 2]
        sigma = m.jitter_sigma_mm(depth_lab)[..., None] * np.array([1.0, 1.0,
                                                                    m.depth_axis_factor])
        err = self.bias_body[idx][:, None] + self.bias_joint[idx] + sigma * n_jitter[idx]
        err = self._real_like(err, idx, depth_lab, facing_cos, sigma * n_jitter[idx])
        err += np.where(vis_lab[..., None], 0.0,
                        self.bias_hidden[idx] + 0.5 * m.hidden_mm * n_hidden_white[idx])
        says = vis_lab
        if m.occluded_medium > 0:  # real k4abt: unseen joints often still say MEDIUM
            says = vis_lab | self.says_medium[idx]
        conf = np.where(says, Confidence.MEDIUM, Confidence.LOW)
        conf = np.where(rng_lab, conf, Confidence.NONE).astype(np.uint8)
        if m.twist_fraction > 0:  # a joint frame turned 180 degrees about its bone (X)
            rot = np.where(self.twisted[idx][..., None, None], rot * _TWIST, rot)
        noise_rot = _small_rotations(n_rot[idx] * np.radians(m.orientation_deg)
                                     * EXTREMITY[:, None])
        if m.orientation_bias_deg > 0:
            noise_rot = noise_rot @ _small_rotations(self.bias_rot[idx])
        quat = matrix_to_quat(noise_rot @ rot)
        ids, pos, quat, conf, n_ghost = self._with_ghost(self.body_id[idx].copy(), pos + err,
                                                         quat, conf, joints, frames, x)
        frame = BodyFrame(int(timestamp_usec), int(frame_id), ids, pos, quat, conf)
        return Report(frame, idx, flip.copy(), n_ghost)

    def _real_like(self, err, idx, depth_mm, facing_cos, white):
        """err (N, J, 3) of the tracked people idx with the real-like noise (REAL_NOISE): the
        correlated error and fixed biases added, the per-frame parts (white jitter `white`,
        correlated error) grown with depth and grazing view, all of it x noisy_factor on the
        noisy sensor."""
        m = self.model
        if not (m.depth_power or m.grazing_gain or m.correlated_mm or m.fixed_bias_mm
                or (m.noisy_sensor == self.index and m.noisy_factor != 1.0)):
            return err
        grow = np.ones(depth_mm.shape)
        if m.depth_power:
            grow = grow * (np.maximum(depth_mm, 0.0) / 2000.0) ** m.depth_power
        if m.grazing_gain:
            edge_on = 1.0 - np.abs(np.clip(facing_cos[idx], -1.0, 1.0))
            grow = grow * (1.0 + m.grazing_gain * edge_on)[:, None]
        err = err + (grow - 1.0)[..., None] * white  # the white part grown
        err = err + grow[..., None] * self.bias_corr[idx] + self.bias_fixed[idx]
        if m.noisy_sensor == self.index:
            err = err * m.noisy_factor
        return err

    # -- realistic effects -----------------------------------------------------------------------

    def _extra_draws(self) -> dict:
        """Every draw of the realistic effects, the same shapes every frame."""
        P, g = self.n_people, self.rng_extra
        return {"persist": g.random(P), "medium": g.random((P, J)), "swap": g.random((P, P)),
                "restart": g.random(), "ghost": g.random(3), "ghost_xyz": g.standard_normal(3),
                "ghost_jitter": g.standard_normal((J, 3)), "ghost_conf": g.random(J),
                "ghost_rot": g.standard_normal((J, 3)), "n_bias_rot": g.standard_normal((P, J, 3)),
                "twist": g.random((P, J))}

    def _restart(self, new, x):
        """A tracker restart: every tracked body gets a new id at once, as if just acquired."""
        m = self.model
        if m.restarts_per_min <= 0 or x["restart"] >= m.restarts_per_min * self.dt_s / 60.0:
            return new
        again = self.tracked & ~new
        for i in np.flatnonzero(again):
            self.body_id[i] = self.next_id
            self.next_id += 1
        self.flipped[again] = False
        self.flip_sticky[again] = False
        return new | again

    def _swap(self, joints, x):
        """People who come close in this sensor's view may leave with each other's ids (the
        tracker follows the wrong one); decided once per encounter."""
        m, P = self.model, self.n_people
        if m.swap_chance <= 0 or P < 2:
            return
        pel = joints[:, 0]
        d = np.linalg.norm(pel[:, None, [0, 2]] - pel[None, :, [0, 2]], axis=2)
        both = self.tracked[:, None] & self.tracked[None, :]
        close = both & (d < m.swap_mm) & ~np.eye(P, dtype=bool)
        entering = close & ~self.close
        self.close = close
        taken = np.zeros(P, bool)
        for i, j in zip(*np.nonzero(np.triu(entering)), strict=True):
            if taken[i] or taken[j] or x["swap"][i, j] >= m.swap_chance:
                continue
            taken[[i, j]] = True
            for arr in (self.body_id, self.bias_body, self.bias_joint, self.flipped,
                        self.flip_sticky, self.flip_left_s, self.bias_corr, self.corr_raw,
                        self.bias_fixed):
                arr[[i, j]] = arr[[j, i]]

    def _orientation_state(self, new, x):
        m = self.model
        if m.occluded_medium > 0:
            redraw = x["medium"] < self.dt_s / m.occluded_medium_s
            u = x["medium"]
            draw = (u * m.occluded_medium_s / self.dt_s) < m.occluded_medium  # u given redraw
            self.says_medium = np.where(redraw, draw, np.where(new[:, None],
                                                               u < m.occluded_medium,
                                                               self.says_medium))
        if m.orientation_bias_deg > 0:
            sigma = np.radians(m.orientation_bias_deg) * np.sqrt(EXTREMITY)[:, None]
            self.bias_rot[new] = sigma * x["n_bias_rot"][new]
            self.bias_rot = self._ou(self.bias_rot, sigma, m.orientation_bias_tau_s,
                                     x["n_bias_rot"])
        if m.twist_fraction > 0:  # a two-state process with the given share of time twisted
            off_rate = self.dt_s / m.twist_mean_s
            on_rate = off_rate * m.twist_fraction / (1.0 - m.twist_fraction)
            u = x["twist"]
            self.twisted = np.where(self.twisted, u >= off_rate, u < on_rate) & self.tracked[:, None]

    def _with_ghost(self, ids, pos, quat, conf, joints, frames, x):
        """Append the current ghost, if any: a false body a few frames long beside a real
        person (a copy of their pose shifted sideways, noisy, mostly LOW), with a new id."""
        m = self.model
        u = x["ghost"]
        seen = np.flatnonzero(self.tracked)
        if self.ghost_left <= 0 and m.ghosts_per_min > 0 and len(seen) \
                and u[0] < m.ghosts_per_min * self.dt_s / 60.0:
            lo, hi = m.ghost_frames
            self.ghost_left = lo + int(u[1] * (hi - lo + 1))
            self.ghost_of = int(seen[int(u[2] * len(seen))])
            self.ghost_id = self.next_id
            self.next_id += 1
            side = -np.sign(joints[self.ghost_of, 0, 0]) or 1.0  # towards the image centre
            self.ghost_offset = np.array([side * (600.0 + 300.0 * abs(x["ghost_xyz"][0])),
                                          30.0 * x["ghost_xyz"][1],
                                          200.0 * x["ghost_xyz"][2]])
            self.ghost_medium = x["ghost_conf"] < 0.3
        if self.ghost_left <= 0:
            return ids, pos, quat, conf, 0
        self.ghost_left -= 1
        g = self.ghost_of
        gpos = joints[g] + self.ghost_offset + 40.0 * x["ghost_jitter"]
        gquat = matrix_to_quat(_small_rotations(np.radians(15.0) * x["ghost_rot"]) @ frames[g])
        gconf = np.where(self.ghost_medium, Confidence.MEDIUM, Confidence.LOW).astype(np.uint8)
        return (np.append(ids, self.ghost_id), np.concatenate([pos, gpos[None]]),
                np.concatenate([quat, gquat[None]]), np.concatenate([conf, gconf[None]]), 1)

    def _flip(self, new, facing_cos, u_flip, u_dur, u_persist, lost):
        m = self.model
        away = facing_cos < np.cos(np.radians(m.facing_away_deg))
        duration = m.flip_min_s - m.flip_mean_s * np.log1p(-u_dur)  # min + exponential
        self.flip_left_s -= self.dt_s
        self.facing_s = np.where(facing_cos > 0.7, self.facing_s + self.dt_s, 0.0)
        self.flip_sticky &= ~lost & (self.facing_s < m.flip_release_s)
        end = self.flipped & ((self.flip_left_s <= 0) | (facing_cos > 0)) & ~self.flip_sticky
        self.flipped &= ~end
        start_new = new & away & (u_flip < m.flip_at_acquire)
        p_start = self.dt_s / m.flip_onset_s
        start = (self.tracked & ~new & ~self.flipped & away & (u_flip < p_start)) | start_new
        self.flipped |= start
        self.flip_left_s = np.where(start, duration, self.flip_left_s)
        if m.flip_persist > 0:  # real k4abt: often mirrored for the whole life of the track
            self.flip_sticky |= start & (u_persist < m.flip_persist)


_TWIST = np.array([1.0, -1.0, -1.0])  # columns X, Y, Z: 180 degrees about the bone (X)


def _small_rotations(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (Rodrigues)."""
    theta = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    k = rotvec / np.maximum(theta, 1e-12)
    K = np.zeros(rotvec.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)
