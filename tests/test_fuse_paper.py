"""The paper matcher: its four steps (step 2 included), ids across body-id changes, and
--paper-exact (no flip repair, no facing check, isolated included, a plain weighted mean)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic import make_rig, rest_pose, write_session
from typer.testing import CliRunner

from kinfuse.cli.app import app
from kinfuse.errors import UsageError
from kinfuse.fuse import fuse_streams
from kinfuse.fuse.flip import FlipDetector
from kinfuse.fuse.match_paper import PaperMatcher, bottleneck_assignment, match_steps
from kinfuse.fuse.merge import Merger
from kinfuse.fuse.pipeline import fuse_instant
from kinfuse.fuse.world import Observations
from kinfuse.score import score_fused
from kinfuse.skeleton import K4ABT32

J = K4ABT32.n_joints
FAR = 900.0  # beyond the 400 mm threshold: not a candidate


# --- the four steps ------------------------------------------------------------------------------


def test_step_2_pairs_what_step_1_left_ambiguous():
    # Bodies b0..b3 (rows) against groups G0..G2. b0's only candidate is G0 (step 1 pairs them);
    # that leaves G1 as b1's only candidate, which step 2 pairs; b2 and b3 both near G2 go to
    # step 4, the nearer one wins.
    D = np.array([[100.0, FAR, FAR],
                  [150.0, 300.0, FAR],
                  [FAR, 50.0, 200.0],
                  [FAR, 250.0, 60.0]])
    steps: dict = {}
    pairs = match_steps(D, 400.0, np.zeros(D.shape, bool), steps)
    assert pairs == [(0, 0), (1, 1), (3, 2)]
    assert steps == {0: 1, 1: 2, 3: 4}
    # Only step 2 gives b1 its group: the smallest-worst-distance assignment of what step 1 left
    # would give G1 to b2 (50 mm) and leave b1 out.
    rest = D[1:, 1:]
    assert sorted(bottleneck_assignment(rest, rest < 400.0)) == [(1, 0), (2, 1)]


def test_step_2_pairs_bodies_on_random_instances():
    rng = np.random.default_rng(7)
    by_step = np.zeros(5, int)
    for _ in range(3000):
        B, G = rng.integers(2, 6, 2)
        D = rng.uniform(0.0, 1000.0, (B, G))
        steps: dict = {}
        pairs = match_steps(D, 400.0, rng.random((B, G)) < 0.2, steps)
        bodies, groups = zip(*pairs, strict=True) if pairs else ((), ())
        assert len(set(bodies)) == len(bodies) and len(set(groups)) == len(groups)
        assert all(D[b, g] < 400.0 for b, g in pairs)
        by_step += np.bincount(list(steps.values()), minlength=5)
    assert by_step[1:].min() > 0, by_step  # every step pairs someone, step 2 included


def test_previous_matchings_choose_and_the_worst_distance_decides_the_rest():
    D = np.array([[200.0, 250], [240, 210]])
    steps: dict = {}
    assert match_steps(D, 400, np.array([[False, True], [True, False]]), steps) == [(0, 1), (1, 0)]
    assert steps == {0: 3, 1: 3}
    assert match_steps(D, 400, np.zeros((2, 2), bool)) == [(0, 0), (1, 1)]


# --- ids across body-id changes ------------------------------------------------------------------


def _walk(frames, people, dt=33_333):
    """Observations per frame: people = [(start xy mm, velocity xy mm/s, body ids per frame
    (None: not seen))], all seen by sensor 0."""
    out = []
    for f in range(frames):
        pos, ids = [], []
        for xy, v, body_ids in people:
            if body_ids[f] is None:
                continue
            shift = np.array([xy[0] + v[0] * f * dt / 1e6, xy[1] + v[1] * f * dt / 1e6, 0.0])
            pos.append(rest_pose() + shift)
            ids.append(body_ids[f])
        n = len(pos)
        out.append((f * dt, Observations(
            np.zeros(n, np.int64), np.array(ids, np.int64), np.array(pos).reshape(n, J, 3),
            np.tile([1.0, 0, 0, 0], (n, J, 1)), np.full((n, J), 2, np.uint8), np.zeros(n, bool))))
    return out


def _fused_ids(matcher, frames):
    flipper, merger = FlipDetector(K4ABT32), Merger()
    seen = []
    for t, obs in frames:
        groups, pos, _, _ = fuse_instant(t, obs, matcher, flipper, merger)
        seen.append({g.id: pos[i, K4ABT32.pelvis_index, :2] for i, g in enumerate(groups)
                     if g.output})
    return seen


def test_ids_kept_when_a_tracker_restarts_its_ids():
    # A walks; B stands 2 m away. At frame 15 the tracker restarts: A, who was body 5, is now
    # body 1, the id B had until then; B becomes body 2. At frame 30 A is lost for 6 frames
    # and comes back as body 3 (a re-found person gets a new id).
    n = 45
    a_ids = [5] * 15 + [1] * 15 + [None] * 6 + [3] * 9
    b_ids = [1] * 15 + [2] * 30
    frames = _walk(n, [((0.0, 0.0), (600.0, 0.0), a_ids), ((0.0, 2000.0), (0.0, 0.0), b_ids)])
    seen = _fused_ids(PaperMatcher(K4ABT32, 1, isolated="include"), frames)
    y0 = rest_pose()[K4ABT32.pelvis_index, 1]
    ids_a = {i for s in seen for i, xy in s.items() if abs(xy[1] - y0) < 500}
    ids_b = {i for s in seen for i, xy in s.items() if abs(xy[1] - y0 - 2000) < 500}
    assert sum(len(s) for s in seen) == 2 * n - 6  # everyone reported, every frame they are seen
    assert len(ids_a) == 1 and len(ids_b) == 1 and ids_a != ids_b, seen


def test_a_newcomer_far_away_gets_a_new_id():
    # A is lost at frame 10; C appears 3 m away at frame 12: not A.
    n = 20
    frames = _walk(n, [((0.0, 0.0), (0.0, 0.0), [1] * 10 + [None] * 10),
                       ((3000.0, 0.0), (0.0, 0.0), [None] * 12 + [2] * 8)])
    seen = _fused_ids(PaperMatcher(K4ABT32, 1, isolated="include"), frames)
    assert set(seen[0]) != set(seen[-1]) and len(seen[-1]) == 1


# --- --paper-exact -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """2 sensors in opposite corners, 3 people walking circles (some seen from behind: the
    simulated tracker reports those mirrored), 6 s."""
    d = tmp_path_factory.mktemp("synth")
    rig = make_rig(2, 3, seed=3, room_mm=6500.0, fov_deg=110.0)
    paths = write_session(rig, d, 6.0)
    return d, paths, d / "truth" / "extrinsics.json"


def test_paper_exact_repairs_no_flips_and_includes_everyone_at_once(session, tmp_path):
    d, paths, ext = session
    default = fuse_streams(paths, ext, tmp_path / "p.jsonl", matcher="paper")
    exact = fuse_streams(paths, ext, tmp_path / "e.jsonl", matcher="paper", paper_exact=True)
    assert default.relabelled_bodies > 0 and exact.relabelled_bodies == 0
    assert exact.matcher == "paper-exact"
    header = json.loads((tmp_path / "e.jsonl").read_text().splitlines()[0])
    assert header["matcher"] == "paper" and header["paper_exact"] is True
    first = json.loads((tmp_path / "e.jsonl").read_text().splitlines()[1])
    assert len(first["bodies"]) > 0  # isolated include: nobody waits to be confirmed
    got, want = score_fused(tmp_path / "e.jsonl", d), score_fused(tmp_path / "p.jsonl", d)
    assert got["flip_recall"] == 0 and want["flip_recall"] > 0.9
    assert got["mirrored_rate"] > want["mirrored_rate"]


def test_paper_exact_merge_is_the_plain_weighted_mean():
    # One person seen by two sensors; sensor 1 puts the left wrist 150 mm off. The default
    # merge down-weights that joint against the consensus; the paper's mean does not.
    wrist = K4ABT32.index("WRIST_LEFT")
    pos = np.stack([rest_pose(), rest_pose()]) + [2000.0, 0, 0]
    pos[1, wrist] += [150.0, 0, 0]
    conf = np.full((2, J), 2, np.uint8)
    conf[0, wrist] = 1  # LOW (0.25) against MEDIUM (0.5)
    obs = Observations(np.array([0, 1]), np.array([1, 1]), pos, np.tile([1.0, 0, 0, 0], (2, J, 1)),
                       conf, np.zeros(2, bool))
    m = PaperMatcher(K4ABT32, 2, isolated="include", facing_check=False)
    _, merged, _, _ = fuse_instant(0, obs, m, None, Merger(iterations=0, ref_weight=0.0))
    want = (0.25 * pos[0, wrist] + 0.5 * pos[1, wrist]) / 0.75
    assert np.allclose(merged[0, wrist], want, atol=1e-9)
    m = PaperMatcher(K4ABT32, 2, isolated="include")
    _, robust, _, _ = fuse_instant(0, obs, m, FlipDetector(K4ABT32), Merger())
    assert abs(robust[0, wrist, 0] - want[0]) > 5.0


def test_paper_exact_refuses_what_contradicts_it(session, tmp_path):
    _, paths, ext = session
    with pytest.raises(UsageError, match="--matcher paper"):
        fuse_streams(paths, ext, tmp_path / "x.jsonl", matcher="tracked", paper_exact=True)
    with pytest.raises(UsageError, match="isolated"):
        fuse_streams(paths, ext, tmp_path / "x.jsonl", matcher="paper", paper_exact=True,
                     isolated="drop")
    assert not (tmp_path / "x.jsonl").exists()


def test_cli_paper_exact(session, tmp_path):
    _, paths, ext = session
    out = tmp_path / "cli.jsonl"
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(ext), "-o", str(out),
                                   "--paper-exact"])
    assert res.exit_code == 0, res.output
    header = json.loads(out.read_text().splitlines()[0])
    assert header["matcher"] == "paper" and header["paper_exact"] is True
    res = CliRunner().invoke(app, ["fuse", *map(str, paths), "-e", str(ext), "-o", str(out),
                                   "--paper-exact", "--matcher", "tracked"])
    assert res.exit_code == 2
