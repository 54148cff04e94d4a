"""Candidate actions: destinations, unreachable and blacklisted clusters, re-visits, padding."""

import math

import numpy as np
import pytest

from jaxslam.spec import GridSpec
from planning.candidates import Blacklist, plan_candidates, plan_with_fallback, revisit_targets
from planning.cells import UNKNOWN, classify, pose_cell, thin_free_space
from planning.settings import PlannerSettings

FREE_P, UNK_P, OCC_P = 0.1, 0.5, 0.95


def cluster_map():
    """18 x 18 room in a wall ring; a 17-cell opening left (15 frontier cells), 16 right (14)."""
    m = np.full((26, 26), UNK_P)
    m[3, 3:23] = m[22, 3:23] = m[3:23, 3] = m[3:23, 22] = OCC_P
    m[4:22, 4:22] = FREE_P
    m[4:21, 3] = UNK_P
    m[6:22, 22] = UNK_P
    return m


UNIT = GridSpec(height=26, width=26, resolution=1.0)
HAND = PlannerSettings(robot_radius=0.0, reach_margin=0.0, step_length=1.0, k_max=4, l_max=30)


def apply_np(pose, u):
    x, y, phi = pose
    d, dphi = u
    return np.array(
        [x + d * math.cos(phi + dphi / 2), y + d * math.sin(phi + dphi / 2), phi + dphi]
    )


def run_controls(pose, controls, mask):
    q = np.asarray(pose, np.float64)
    for u in controls[mask]:
        q = apply_np(q, u.astype(np.float64))
    return q


def test_hand_map_destination_and_cost():
    pose = np.array([12.5, 12.5, 0.0])  # cell (12, 12)
    c = plan_candidates(cluster_map(), UNIT, pose, settings=HAND)
    assert c.n == 1 and c.kinds == ["explore"]
    assert c.cluster_sizes.tolist() == [15]
    # the cluster is col 4, rows 5..19: centre (12, 4), itself reachable -> destination
    np.testing.assert_allclose(c.targets, [[4.5, 12.5]])
    np.testing.assert_allclose(c.destinations, [[4.5, 12.5]])
    assert c.path_lengths[0] == pytest.approx(8.0)
    assert c.skipped == []
    assert not c.termination.done
    end = run_controls(pose, c.controls[0], c.mask[0])
    # exact up to the float32 rounding of the stored controls (8 steps, dphi = pi)
    assert np.hypot(*(end[:2] - c.destinations[0])) < 1e-5


def test_destination_is_the_reachable_cell_nearest_the_centre():
    # radius 1 cell: the thinned space drops every cell with a non-free 4-neighbour, so no
    # frontier cell (col 4) is on it; a frontier cell is reachable when a thinned cell lies
    # within radius + margin = 1 cell, and the path ends there (col 5)
    s = PlannerSettings(robot_radius=1.0, reach_margin=0.0, step_length=1.0)
    pose = np.array([12.5, 12.5, 0.0])
    c = plan_candidates(cluster_map(), UNIT, pose, settings=s)
    np.testing.assert_allclose(c.targets, [[4.5, 12.5]])
    np.testing.assert_allclose(c.destinations, [[5.5, 12.5]])
    assert c.path_lengths[0] == pytest.approx(7.0)
    # a pillar at (12, 6) takes (12, 5) off the thinned space: the centre cell (12, 4) is now
    # unreachable and the next nearest, (11, 4) (tied with (13, 4), first in raster order),
    # becomes the target
    m = cluster_map()
    m[12, 6] = OCC_P
    c = plan_candidates(m, UNIT, pose, settings=s)
    assert c.cluster_sizes.tolist() == [15]
    np.testing.assert_allclose(c.targets, [[4.5, 11.5]])
    np.testing.assert_allclose(c.destinations, [[5.5, 11.5]])
    assert c.path_lengths[0] == pytest.approx(4.0 + 3.0 * math.sqrt(2.0))  # around the pillar


def test_unreachable_cluster_is_reported_not_crashed_on():
    m = cluster_map()
    m[4:22, 10] = OCC_P  # seal the left part of the room off
    c = plan_candidates(m, UNIT, np.array([15.5, 12.5, 0.0]), settings=HAND)
    assert c.n == 0 and not c.valid.any() and not c.mask.any()
    assert [(s.kind, s.size, s.reason) for s in c.skipped] == [("explore", 15, "unreachable")]
    assert c.termination.done and c.termination.reason.startswith("unreachable")


def test_blacklist_skips_then_expires():
    bl = Blacklist(radius=1.0, duration=10)
    pose = np.array([12.5, 12.5, 0.0])
    first = plan_candidates(cluster_map(), UNIT, pose, settings=HAND, blacklist=bl, now=0)
    bl.add(first.destinations[0], now=5)
    banned = plan_candidates(cluster_map(), UNIT, pose, settings=HAND, blacklist=bl, now=14)
    assert banned.n == 0 and banned.skipped[0].reason == "blacklisted"
    assert banned.termination.done
    back = plan_candidates(cluster_map(), UNIT, pose, settings=HAND, blacklist=bl, now=15)
    assert back.n == 1 and len(bl) == 0


def test_blacklist_lifts_each_ban_once():
    bl = Blacklist(radius=1.0, duration=100)
    bl.add([2.0, 2.0], now=0)
    bl.add([9.0, 9.0], now=0)
    assert bl.lift(now=10) == 2 and len(bl) == 0 and not bl.contains([2.0, 2.0], now=10)
    bl.add([2.5, 2.0], now=20)  # within the radius of a lifted ban: final
    bl.add([5.0, 5.0], now=20)  # a new place: liftable
    assert bl.lift(now=30) == 1
    assert bl.contains([2.0, 2.0], now=30) and not bl.contains([5.0, 5.0], now=30)
    assert bl.lift(now=31) == 0 and len(bl) == 1
    assert not bl.contains([2.0, 2.0], now=120)  # a final ban still expires


def house():
    """A 3 x 2.4 a.u. two-room map at 0.02, right part unexplored."""
    spec = GridSpec(height=140, width=170, resolution=0.02, origin_x=-0.4, origin_y=-0.4)
    p = np.full(spec.shape, UNK_P)
    p[10:130, 10:160] = FREE_P
    p[10:130, 120:160] = UNK_P
    p[8:11, 8:162] = p[129:132, 8:162] = p[8:132, 8:11] = OCC_P
    p[8:70, 70:73] = p[100:132, 70:73] = OCC_P  # inner wall with a door
    return spec, p


def test_candidates_follow_their_paths_and_keep_shape():
    spec, p = house()
    s = PlannerSettings()
    traj = np.stack([np.linspace(1.0, 0.0, 80), np.linspace(1.8, 0.0, 80), np.zeros(80)], 1)
    shapes = []
    for pose in (np.array([0.0, 0.0, 0.3]), np.array([1.5, 1.2, -2.0])):
        c = plan_candidates(p, spec, pose, traj, s)
        shapes.append(
            (c.controls.shape, c.controls.dtype, c.mask.shape, c.mask.dtype, c.valid.shape)
        )
        assert c.n >= 1 and "explore" in c.kinds
        assert np.all(c.controls[~c.mask] == 0)
        assert np.all(np.abs(c.controls[..., 0]) <= s.step_length + 1e-6)
        for k in range(c.n):
            m = c.mask[k]
            assert m.sum() == min(c.n_controls[k], s.l_max)
            assert np.all(m[: m.sum()])  # controls are a prefix
            end = run_controls(pose, c.controls[k], m)
            if not c.truncated[k]:
                assert np.hypot(*(end[:2] - c.destinations[k])) < s.step_length
            # the path ends at the destination and its cells are traversable
            np.testing.assert_allclose(c.paths[k][-1], c.destinations[k])
            cells = np.floor((c.paths[k] - [spec.origin_x, spec.origin_y]) / spec.resolution)
            cells = cells.astype(int)
            assert c.traversable[cells[:, 1], cells[:, 0]].all()
    assert (
        shapes[0]
        == shapes[1]
        == ((s.k_max, s.l_max, 2), np.float32, (s.k_max, s.l_max), np.bool_, (s.k_max,))
    )


def test_candidates_carry_the_escape_zone_of_a_robot_next_to_a_wall():
    """The escape zone the paths may use: empty with the robot on the thinned space, else
    the traversable cells off the space thinned by the planning radius, the robot's among
    them (what the mission's path check exempts)."""
    spec, p = house()
    s = PlannerSettings()
    open_floor = plan_candidates(p, spec, np.array([0.8, 0.6, 0.0]), None, s)
    assert not open_floor.escape.any()
    pose = np.array([-0.12, 0.6, 0.0])  # 0.06 from the left wall's face (x = -0.18)
    c = plan_candidates(p, spec, pose, None, s)
    thin = thin_free_space(c.frontiers.classes, s.robot_radius, spec.resolution,
                           s.unknown_speck_cells)
    assert c.escape.any() and not thin[pose_cell(pose, spec)]
    np.testing.assert_array_equal(c.escape, c.traversable & ~thin)
    assert c.escape[pose_cell(pose, spec)]


def test_revisit_targets_are_old_known_spread_and_away():
    spec, p = house()
    s = PlannerSettings(n_revisit=3)
    traj = np.stack([np.linspace(0.0, 1.1, 120), np.linspace(0.0, 1.9, 120), np.zeros(120)], 1)
    pose = traj[-1]
    idx = revisit_targets(traj, classify(p, s), spec, pose, s)
    assert 1 <= len(idx) <= 3
    assert np.all(idx < len(traj) - s.revisit_min_age)
    pts = traj[idx, :2]
    assert np.all(np.hypot(*(pts - pose[:2]).T) >= s.revisit_min_distance)
    for a in range(len(pts)):
        for b in range(a):
            assert np.hypot(*(pts[a] - pts[b])) >= s.revisit_min_distance
    # the first pick is the eligible pose farthest from the robot, eligibility recomputed here
    # by plain slicing (poses near the outer wall see unknown space beyond it: not eligible)
    classes = classify(p, s)
    half = round(s.revisit_window / spec.resolution)
    padded = np.pad(classes != UNKNOWN, half, constant_values=False)
    eligible = []
    for k in range(len(traj) - s.revisit_min_age):
        j, i = np.floor((traj[k, :2] - [spec.origin_x, spec.origin_y]) / spec.resolution)
        i, j = int(i), int(j)
        win = padded[i : i + 2 * half + 1, j : j + 2 * half + 1]
        far = np.hypot(*(traj[k, :2] - pose[:2])) >= s.revisit_min_distance
        if far and win.mean() >= s.revisit_known_fraction:
            eligible.append(k)
    assert 0 not in eligible and len(eligible) > 10
    assert set(idx.tolist()) <= set(eligible)
    d = np.hypot(*(traj[eligible, :2] - pose[:2]).T)
    assert idx[0] == eligible[int(np.argmax(d))]
    c = plan_candidates(p, spec, pose, traj, s)
    assert c.kinds.count("revisit") == len(idx)
    # a trajectory through unknown space gives no re-visit target
    lost = np.stack([np.full(60, 2.6), np.linspace(0.2, 2.0, 60), np.zeros(60)], 1)
    assert len(revisit_targets(lost, classify(p, s), spec, pose, s)) == 0


def test_more_clusters_than_slots_are_reported():
    spec, p = house()
    p[40:50, 10:60] = UNK_P  # extra unknown patches make extra clusters
    p[90:100, 10:60] = UNK_P
    s = PlannerSettings(k_max=2, n_revisit=0)
    c = plan_candidates(p, spec, np.array([0.8, 0.8, 0.0]), None, s)
    assert c.n == 2
    over = [x for x in c.skipped if x.reason == "over_k_max"]
    assert len(over) >= 1
    assert np.all(np.diff(c.path_lengths) >= 0)  # nearest first
    assert not c.termination.done


def test_bad_inputs_are_named():
    spec, p = house()
    with pytest.raises(ValueError, match="outside the grid"):
        plan_candidates(p, spec, np.array([50.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="GridSpec says"):
        plan_candidates(p[:-1], spec, np.array([0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="trajectory"):
        plan_candidates(p, spec, np.array([0.0, 0.0, 0.0]), np.zeros((5, 2)))


def test_decision_figure(tmp_path):
    import matplotlib.image as mpimg

    from experiments.figures.decision import plot_decision

    spec, p = house()
    pose = np.array([0.0, 0.0, 0.3])
    c = plan_candidates(p, spec, pose)
    out = tmp_path / "decision.png"
    plot_decision(out, p, spec, pose, c, chosen=0)
    img = mpimg.imread(out)[..., :3]
    magenta = (img[..., 0] > 0.8) & (img[..., 1] < 0.3) & (img[..., 2] > 0.8)
    blue = (img[..., 0] < 0.2) & (img[..., 1] < 0.2) & (img[..., 2] > 0.8)
    green = (img[..., 0] < 0.3) & (img[..., 1] > 0.8) & (img[..., 2] < 0.3)
    assert magenta.sum() > 20 and blue.sum() > 20 and green.sum() > 20
    with pytest.raises(ValueError, match="chosen candidate"):
        plot_decision(tmp_path / "x.png", p, spec, pose, c, chosen=c.n)


def test_renyi_ties_go_to_the_shortest_exploration_path():
    import dataclasses

    from jaxslam.spec import FilterSpec, SensorSpec
    from planning.planners import make_planner
    from planning.reward_settings import RewardSettings

    base = plan_candidates(cluster_map(), UNIT, np.array([12.5, 12.5, 0.0]), None, HAND)
    c = dataclasses.replace(base, kinds=["explore", "explore", "revisit", "explore"],
                            path_lengths=np.array([3.0, 1.0, 0.5, 2.0]),
                            valid=np.ones(4, bool))
    spec = FilterSpec(grid=UNIT, sensor=SensorSpec(n_beams=8), n_particles=2)

    def choose(rewards, tol):
        planner = make_planner("renyi", spec, RewardSettings(tie_tolerance=tol),
                               reward_fn=lambda *a: np.asarray(rewards))
        return planner(None, None, c, None, None).index

    assert choose([10.0, 9.95, 10.0, 5.0], 1e-4) == 0  # exploration beats a tied re-visit
    assert choose([10.0, 9.95, 10.0, 5.0], 0.01) == 1  # 9.95 ties within 1 %: shortest wins
    assert choose([9.0, 8.0, 10.0, 5.0], 1e-4) == 2  # a strictly better re-visit wins
    with pytest.raises(ValueError, match="tie_tolerance"):
        RewardSettings(tie_tolerance=-0.1)


def test_renyi_ties_within_the_monte_carlo_error():
    """``tie_se``: a candidate below the best by no more than ``z`` standard errors of the
    paired per-draw differences ties (and the shortest exploration path among the tied wins);
    hand-computed standard errors."""
    import dataclasses

    from jaxslam.spec import FilterSpec, SensorSpec
    from planning.planners import make_planner, tied_slots
    from planning.reward_settings import RewardSettings

    # Slot 0 is best (mean 10). Slot 1: differences to slot 0 are (0, 1, 0, 1) -> mean 0.5,
    # sd 0.57735, SE 0.288675; slot 2: differences (2, 2, 2, 2) -> mean 2, SE 0 (a sure gap).
    draws = np.array([[10.0, 11.0, 9.0, 10.0],
                      [10.0, 10.0, 9.0, 9.0],
                      [8.0, 9.0, 7.0, 8.0],
                      [0.0, 0.0, 0.0, 0.0]])
    rewards = draws.mean(axis=1)
    valid = np.array([True, True, True, False])
    se1 = np.std([0.0, 1.0, 0.0, 1.0], ddof=1) / 2.0
    assert se1 == pytest.approx(0.288675, rel=1e-5)
    z_in, z_out = 0.5 / se1 + 1e-6, 0.5 / se1 - 1e-6
    np.testing.assert_array_equal(tied_slots(rewards, valid, 0.0, draws, z_in),
                                  [True, True, False, False])
    np.testing.assert_array_equal(tied_slots(rewards, valid, 0.0, draws, z_out),
                                  [True, False, False, False])
    np.testing.assert_array_equal(tied_slots(rewards, valid, 0.0, draws, 0.0),
                                  [True, False, False, False])  # off: the tolerance alone
    np.testing.assert_array_equal(tied_slots(rewards, valid, 0.0, None, 50.0),
                                  [True, False, False, False])  # no draws: the tolerance alone
    # unpaired draws: SE = sqrt((var_0 + var_1) / J) = sqrt((2/3 + 1/3) / 4) = 0.5
    np.testing.assert_array_equal(
        tied_slots(rewards, valid, 0.0, draws, 1.0 + 1e-6, paired=False), [True, True, False,
                                                                           False])
    np.testing.assert_array_equal(
        tied_slots(rewards, valid, 0.0, draws, 1.0 - 1e-6, paired=False), [True, False, False,
                                                                           False])

    base = plan_candidates(cluster_map(), UNIT, np.array([12.5, 12.5, 0.0]), None, HAND)
    c = dataclasses.replace(base, kinds=["explore", "explore", "explore", "explore"],
                            path_lengths=np.array([3.0, 1.0, 0.5, 2.0]), valid=valid)
    spec = FilterSpec(grid=UNIT, sensor=SensorSpec(n_beams=8), n_particles=2)

    class Fake:
        def __call__(self, *a):
            return rewards

        def evaluate_draws(self, *a):
            return rewards, draws

    def choose(z):
        planner = make_planner("renyi", spec, RewardSettings(tie_tolerance=0.0, tie_se=z,
                                                             n_draws=4), reward_fn=Fake())
        return planner(None, None, c, None, None)

    ch = choose(z_in)
    assert ch.index == 1 and ch.tied.tolist() == [True, True, False, False]  # shortest tied
    assert choose(z_out).index == 0
    assert choose(0.0).index == 0
    with pytest.raises(ValueError, match="evaluate_draws"):
        make_planner("renyi", spec, RewardSettings(tie_se=2.0), reward_fn=lambda *a: rewards)
    with pytest.raises(ValueError, match="tie_se"):
        RewardSettings(tie_se=-1.0)
    with pytest.raises(ValueError, match="n_draws >= 2"):
        RewardSettings(tie_se=2.0, n_draws=1)


def test_fallback_plans_through_a_door_only_the_tight_radius_passes():
    # Two free rooms split by a wall at columns 60-62 with a door of 18 cells (0.36 a.u.),
    # unknown space beyond the right room's far wall gap: a frontier the robot can only
    # reach through the door. A disc of radius 0.2 (10 cells) needs a 21-cell gap, one of
    # 0.15 (7.5 cells) a 16-cell gap.
    res = 0.02
    spec = GridSpec(height=100, width=140, resolution=res)
    prob = np.full(spec.shape, 0.05)
    prob[:2, :] = prob[-2:, :] = 0.95
    prob[:, :2] = 0.95
    prob[:, 60:63] = 0.95
    prob[41:59, 60:63] = 0.05  # the door
    prob[:, 120:] = 0.5  # unknown beyond x = 2.4
    pose = np.array([0.6, 1.0, 0.0])
    wide = PlannerSettings(robot_radius=0.2, min_cluster_size=14)
    plain = plan_candidates(prob, spec, pose, None, wide)
    assert plain.termination.done and plain.termination.reason.startswith("unreachable")
    cands, tight = plan_with_fallback(prob, spec, pose, None, wide, tight_radius=0.15)
    assert tight and not cands.termination.done
    k = int(np.argmax(cands.valid))
    path = np.asarray(cands.waypoints[k])
    assert path[-1, 0] > 1.26  # ends beyond the wall (x = 1.20-1.26) ...
    # sample the waypoint polyline every quarter cell
    pts = np.concatenate([a + np.linspace(0, 1, 200)[:, None] * (b - a)
                          for a, b in zip(path[:-1], path[1:])])
    cols = (pts[:, 0] - spec.origin_x) / res - 0.5
    rows = (pts[:, 1] - spec.origin_y) / res - 0.5
    through = (cols > 59) & (cols < 63)
    assert through.any() and np.all((rows[through] >= 41) & (rows[through] <= 58))  # by the door
    # a radius that does not pass the door either gives the plain result back
    same, tight = plan_with_fallback(prob, spec, pose, None, wide, tight_radius=0.19)
    assert not tight and same.termination.done


def _stranded_map():
    """Two free rooms split by a wall at columns 60-62 with a door of 12 cells (0.24 a.u.),
    too narrow on the map for a radius of 0.2 or 0.15 (21 and 16 cells); the left room is
    unknown beyond column 14 (a frontier there), the right room is closed."""
    res = 0.02
    spec = GridSpec(height=100, width=140, resolution=res)
    prob = np.full(spec.shape, 0.05)
    prob[:2, :] = prob[-2:, :] = 0.95
    prob[:, -2:] = 0.95
    prob[:, 60:63] = 0.95
    prob[44:56, 60:63] = 0.05  # the door, drawn narrow
    prob[2:-2, :14] = 0.5  # unknown at the left
    return spec, prob


def test_a_stranded_robot_goes_back_the_way_it_came():
    """The robot crossed the door, which the map now draws narrower than the robot: from the
    right room every cluster is unreachable on the robot's own radius too. It is stranded
    (no point of its path beyond 1 a.u. is reachable), so the last try plans on its path's
    free cells as well and goes back through the door; a robot that never came through keeps
    the plain end (not stranded), and so does one with no path."""
    spec, prob = _stranded_map()
    wide = PlannerSettings(robot_radius=0.2, min_cluster_size=14)
    pose = np.array([1.7, 1.0, 0.0])
    came = np.stack([np.linspace(0.5, 1.7, 61), np.full(61, 1.0), np.zeros(61)], axis=1)
    plain, tight = plan_with_fallback(prob, spec, pose, None, wide, tight_radius=0.15)
    assert not tight and plain.termination.done
    assert plain.termination.reason.startswith("unreachable")
    cands, tight = plan_with_fallback(prob, spec, pose, came, wide, tight_radius=0.15)
    assert tight and not cands.termination.done
    k = next(i for i, kind in enumerate(cands.kinds) if kind == "explore")
    path = np.asarray(cands.paths[k])
    assert path[-1, 0] < 1.2  # ends in the left room ...
    cols = (path[:, 0] - spec.origin_x) / spec.resolution - 0.5
    rows = (path[:, 1] - spec.origin_y) / spec.resolution - 0.5
    through = (cols > 59) & (cols < 63)
    assert through.any() and np.all(np.abs(rows[through] - 49.5) <= 1.0)  # along its path
    # Not stranded: the path lies in the right room, which the robot can reach.
    stayed = np.stack([np.linspace(2.5, 1.7, 41), np.full(41, 1.0), np.zeros(41)], axis=1)
    same, tight = plan_with_fallback(prob, spec, pose, stayed, wide, tight_radius=0.15)
    assert not tight and same.termination.done
    # A path with nothing farther than revisit_min_distance: nothing to go back to.
    short = came[-40:]
    same, tight = plan_with_fallback(prob, spec, pose, short, wide, tight_radius=0.15)
    assert not tight and same.termination.done
